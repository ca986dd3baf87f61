"""HTTP routes of fit jobs: thin adapters to :class:`lipsdf.service.jobs.service.JobService`."""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from .transport import read_file_upload

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

MESH_FORM = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["mesh"], "properties": {
        "mesh": {"type": "string", "format": "binary", "description": "The mesh (.obj .stl .ply .off .glb .gltf)"},
        "options": {"type": "string", "description": 'lipsdf fit options as JSON, e.g. {"preset": "fast"}'},
        "model_id": {"type": "string", "description": "Id of the model to create (default: file name + suffix)"},
    }}}}}}


@router.post("", status_code=202, summary="Submit a mesh to fit (checked before it is queued)",
             responses={200: {"description": "The Idempotency-Key named an existing job, returned as is"}},
             openapi_extra=MESH_FORM)
async def submit_job(request: Request) -> JSONResponse:
    jobs = request.app.state.jobs
    file_name, data, fields = await read_file_upload(
        request, request.app.state.settings.job_max_upload_bytes, "mesh", "the mesh file")
    job, created = await run_in_threadpool(jobs.submit, data, file_name, fields.get("options"),
                                           fields.get("model_id") or None, request.headers.get("idempotency-key"))
    return JSONResponse(job.to_json(), status_code=202 if created else 200,
                        headers={"Location": f"/v1/jobs/{job.id}"})


@router.get("", summary="List jobs, newest first")
async def list_jobs(request: Request, state: str | None = None,
                    limit: int = Query(100, ge=1, le=1000)) -> dict:
    jobs = await run_in_threadpool(request.app.state.jobs.list, state, limit)
    return {"jobs": [job.to_json() for job in jobs]}


@router.get("/{job_id}", summary="A job's state and progress")
async def get_job(job_id: str, request: Request) -> dict:
    return (await run_in_threadpool(request.app.state.jobs.get, job_id)).to_json()


@router.delete("/{job_id}", summary="Cancel a job (a queued one never starts; a running one stops)")
async def cancel_job(job_id: str, request: Request) -> dict:
    return (await run_in_threadpool(request.app.state.jobs.cancel, job_id)).to_json()
