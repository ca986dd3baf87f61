"""The distributed job queue: the same :class:`~lipsdf.service.jobs.queue.JobQueue` on a Redis server.

Selected with ``LIPSDF_QUEUE_URL=redis://host:6379/0``; the API replicas and
every worker, on any machine, point at the same Redis. The uploaded meshes
stay on the store's shared volume (``STORE/.jobs/uploads``).

Why redis-py with server-side Lua rather than RQ, arq or Celery: those
libraries bring their own worker model (they pickle a Python call, run it in
their worker and own its retries), while the API and ``lipsdf worker`` need
the claim/lease/heartbeat protocol of :class:`JobQueue` and a record they can
list, cancel and report progress on. Every operation that changes a job is
one Lua script, which Redis runs atomically (no other command runs in
between), so a claim cannot hand a job to two workers, and every lease check
and the change it guards happen together.

Layout under ``prefix`` (default ``lipsdf:jobs``):

* ``P:job:ID`` hash: the job's scalar fields (absent field = None) with
  ``options`` and ``error`` as JSON;
* ``P:details:ID`` hash: one JSON value per top-level details key, so merging
  details is an ``HSET`` (``dict.update``) with no JSON decoding in Lua;
* ``P:state:STATE`` sorted sets of job ids by submission ``seq`` (the queued
  one is the queue, oldest first); ``P:leases``: running jobs by lease expiry;
* ``P:seq`` counter, ``P:idempotency`` hash key -> id, ``P:claims`` list
  (the audit log of claims, as in the SQLite queue).

The scripts name keys they compute from the prefix, so this needs one Redis
(a primary with replicas is fine), not Redis Cluster. Durability is the
server's: run Redis with ``appendonly yes`` so queued jobs survive its restart.
"""

from __future__ import annotations

import json
import statistics
import time
import uuid

import redis

from lipsdf.service.core.errors import JobConflict, JobNotFound, QueueFull

from .model import ERROR_WORKER_LOST, STATES, SUCCEEDED, Job, JobSpec, Lease
from .queue import JobQueue
from .sqlite_queue import DEFAULT_RETRY_AFTER_S, RETRY_AFTER_RANGE_S

DEFAULT_PREFIX = "lipsdf:jobs"

# Shared by the scripts: ARGV[1] is always the key prefix, ARGV[2] the time (Unix seconds).
_LUA_COMMON = """
local p = ARGV[1]
local now = ARGV[2]
local function job_key(id) return p .. ':job:' .. id end
local function move(id, from, to)
  local seq = redis.call('HGET', job_key(id), 'seq')
  redis.call('ZREM', p .. ':state:' .. from, id)
  redis.call('ZADD', p .. ':state:' .. to, seq, id)
  redis.call('HSET', job_key(id), 'state', to)
end
local function holds(id, worker_id, attempt)
  local v = redis.call('HMGET', job_key(id), 'state', 'worker_id', 'attempts')
  return v[1] == 'running' and v[2] == worker_id and v[3] == attempt
end
local function merge_details(id, first)
  for i = first, #ARGV, 2 do
    redis.call('HSET', p .. ':details:' .. id, ARGV[i], ARGV[i + 1])
  end
end
local function requeue_expired()
  local expired = redis.call('ZRANGEBYSCORE', p .. ':leases', '-inf', '(' .. now)
  for _, id in ipairs(expired) do
    local key = job_key(id)
    local v = redis.call('HMGET', key, 'attempts', 'max_attempts', 'worker_id')
    redis.call('ZREM', p .. ':leases', id)
    if tonumber(v[1]) >= tonumber(v[2]) then
      local message = 'the worker running this job stopped responding (its lease expired) on ' .. v[1] ..
                      ' of ' .. v[2] .. ' allowed attempts; giving up'
      move(id, 'running', 'failed')
      redis.call('HSET', key, 'finished', now, 'message', message, 'installing', '0',
                 'error', cjson.encode({code = '""" + ERROR_WORKER_LOST + """', message = message}))
      redis.call('HDEL', key, 'lease_expires')
    else
      move(id, 'running', 'queued')
      redis.call('HSET', key, 'installing', '0', 'message', 'requeued: worker ' .. tostring(v[3]) ..
                 ' stopped responding (attempt ' .. v[1] .. ' of ' .. v[2] .. ')')
      redis.call('HDEL', key, 'stage', 'worker_id', 'lease_expires')
    end
  end
  return expired
end
"""

# ARGV: p, now, id, idempotency_key or '', fingerprint, max_queued or '', then field/value pairs.
_SUBMIT = _LUA_COMMON + """
local id, key, fingerprint, max_queued = ARGV[3], ARGV[4], ARGV[5], ARGV[6]
if key ~= '' then
  local existing = redis.call('HGET', p .. ':idempotency', key)
  if existing then
    return {'existing', existing, redis.call('HGET', job_key(existing), 'fingerprint')}
  end
end
if max_queued ~= '' then
  local waiting = redis.call('ZCARD', p .. ':state:queued')
  if waiting >= tonumber(max_queued) then return {'full', tostring(waiting)} end
end
local seq = redis.call('INCR', p .. ':seq')
for i = 7, #ARGV, 2 do redis.call('HSET', job_key(id), ARGV[i], ARGV[i + 1]) end
redis.call('HSET', job_key(id), 'id', id, 'seq', seq, 'state', 'queued', 'created', now, 'progress', '0',
           'attempts', '0', 'installing', '0', 'message', 'waiting for a worker')
redis.call('ZADD', p .. ':state:queued', seq, id)
if key ~= '' then redis.call('HSET', p .. ':idempotency', key, id) end
return {'created', id}
"""

# ARGV: p, now, id.
_CANCEL = _LUA_COMMON + """
local id = ARGV[3]
local v = redis.call('HMGET', job_key(id), 'state', 'installing')
if not v[1] then return {'missing'} end
if v[1] == 'cancelled' then return {'ok'} end
if v[1] == 'succeeded' or v[1] == 'failed' then return {'done', v[1]} end
if v[2] == '1' then return {'installing'} end
local message = 'cancelled while running'
if v[1] == 'queued' then message = 'cancelled before it started' end
move(id, v[1], 'cancelled')
redis.call('HSET', job_key(id), 'finished', now, 'message', message)
redis.call('HDEL', job_key(id), 'lease_expires')
redis.call('ZREM', p .. ':leases', id)
return {'ok'}
"""

_REQUEUE_EXPIRED = _LUA_COMMON + "return requeue_expired()"

# ARGV: p, now, worker_id, lease_s. Returns {id, attempt} or false.
_CLAIM = _LUA_COMMON + """
requeue_expired()
local first = redis.call('ZRANGE', p .. ':state:queued', 0, 0)
if #first == 0 then return false end
local id, worker_id = first[1], ARGV[3]
local expires = tonumber(now) + tonumber(ARGV[4])
move(id, 'queued', 'running')
local attempt = redis.call('HINCRBY', job_key(id), 'attempts', 1)
redis.call('HSET', job_key(id), 'worker_id', worker_id, 'lease_expires', tostring(expires), 'stage', 'loading',
           'message', 'starting')
redis.call('HSETNX', job_key(id), 'started', now)
redis.call('ZADD', p .. ':leases', expires, id)
redis.call('RPUSH', p .. ':claims',
           cjson.encode({job_id = id, attempt = attempt, worker_id = worker_id, claimed = tonumber(now)}))
return {id, attempt}
"""

# The lease scripts: ARGV p, now, job_id, worker_id, attempt, then their own arguments.
_LEASE_GUARD = _LUA_COMMON + """
local id = ARGV[3]
if not holds(id, ARGV[4], ARGV[5]) then return 0 end
"""

# ARGV[6]: lease_s.
_HEARTBEAT = _LEASE_GUARD + """
local expires = tonumber(now) + tonumber(ARGV[6])
redis.call('HSET', job_key(id), 'lease_expires', tostring(expires))
redis.call('ZADD', p .. ':leases', expires, id)
return 1
"""

# ARGV[6..9]: lease_s, stage, progress, message, then details pairs.
_PROGRESS = _LEASE_GUARD + """
local expires = tonumber(now) + tonumber(ARGV[6])
local progress = math.max(tonumber(redis.call('HGET', job_key(id), 'progress')), tonumber(ARGV[8]))
redis.call('HSET', job_key(id), 'stage', ARGV[7], 'progress', tostring(progress), 'message', ARGV[9],
           'lease_expires', tostring(expires))
redis.call('ZADD', p .. ':leases', expires, id)
merge_details(id, 10)
return 1
"""

_BEGIN_INSTALL = _LEASE_GUARD + """
redis.call('HSET', job_key(id), 'installing', '1', 'message', 'installing the model')
return 1
"""

# Then details pairs.
_COMPLETE = _LEASE_GUARD + """
move(id, 'running', 'succeeded')
redis.call('HSET', job_key(id), 'progress', '1', 'message', 'done', 'finished', now, 'installing', '0')
redis.call('HDEL', job_key(id), 'lease_expires')
redis.call('ZREM', p .. ':leases', id)
merge_details(id, 6)
return 1
"""

# ARGV[6..7]: error JSON, message, then details pairs.
_FAIL = _LEASE_GUARD + """
move(id, 'running', 'failed')
redis.call('HSET', job_key(id), 'error', ARGV[6], 'message', ARGV[7], 'finished', now, 'installing', '0')
redis.call('HDEL', job_key(id), 'lease_expires')
redis.call('ZREM', p .. ':leases', id)
merge_details(id, 8)
return 1
"""

# ARGV[6]: message.
_RELEASE = _LEASE_GUARD + """
move(id, 'running', 'queued')
redis.call('HINCRBY', job_key(id), 'attempts', -1)
redis.call('HSET', job_key(id), 'message', ARGV[6], 'installing', '0')
redis.call('HDEL', job_key(id), 'stage', 'worker_id', 'lease_expires')
redis.call('ZREM', p .. ':leases', id)
return 1
"""


def _number(text: str) -> str:
    """A float as Lua's tonumber reads it back exactly (``repr`` round-trips)."""
    return repr(float(text))


def _details_args(details: dict | None) -> list[str]:
    return [part for key, value in (details or {}).items() for part in (key, json.dumps(value))]


def _optional_float(fields: dict, name: str) -> float | None:
    return float(fields[name]) if name in fields else None


def _job(fields: dict, details: dict) -> Job:
    return Job(
        id=fields["id"], state=fields["state"], model_id=fields["model_id"], options=json.loads(fields["options"]),
        mesh_file=fields["mesh_file"], file_name=fields["file_name"], created=float(fields["created"]),
        stage=fields.get("stage"), progress=float(fields["progress"]), message=fields.get("message"),
        error=json.loads(fields["error"]) if "error" in fields else None,
        started=_optional_float(fields, "started"), finished=_optional_float(fields, "finished"),
        attempts=int(fields["attempts"]), max_attempts=int(fields["max_attempts"]),
        worker_id=fields.get("worker_id"), lease_expires=_optional_float(fields, "lease_expires"),
        installing=fields.get("installing") == "1",
        details={key: json.loads(value) for key, value in details.items()},
    )


class RedisJobQueue(JobQueue):
    """The :class:`~lipsdf.service.jobs.queue.JobQueue` on a Redis server.

    Parameters
    ----------
    url : str
      ``redis://[:password@]host:port/db`` (``rediss://`` for TLS).
    prefix : str
      Key prefix, so several stores (or tests) can share one Redis.
    clock : callable
      Seconds since the epoch; leases compare across machines, so wall time
      (passed to the scripts rather than Redis's own clock so that tests can
      move time).
    """

    def __init__(self, url: str, *, prefix: str = DEFAULT_PREFIX, clock=time.time):
        self.url = url
        self.prefix = prefix
        self._clock = clock
        self._redis = redis.Redis.from_url(url, decode_responses=True)
        # register_script runs EVALSHA and loads the script again if the server forgot it.
        self._submit = self._redis.register_script(_SUBMIT)
        self._cancel = self._redis.register_script(_CANCEL)
        self._requeue = self._redis.register_script(_REQUEUE_EXPIRED)
        self._claim = self._redis.register_script(_CLAIM)
        self._heartbeat = self._redis.register_script(_HEARTBEAT)
        self._progress = self._redis.register_script(_PROGRESS)
        self._begin_install = self._redis.register_script(_BEGIN_INSTALL)
        self._complete = self._redis.register_script(_COMPLETE)
        self._fail = self._redis.register_script(_FAIL)
        self._release = self._redis.register_script(_RELEASE)

    # ------------------------------------------------------------ plumbing
    def _key(self, *parts: str) -> str:
        return ":".join((self.prefix, *parts))

    def _run(self, script, *args) -> object:
        return script(args=[self.prefix, _number(self._clock()), *args])

    def _run_leased(self, script, lease: Lease, *args) -> bool:
        return self._run(script, lease.job_id, lease.worker_id, str(lease.attempt), *args) == 1

    def _fetch(self, job_ids: list[str]) -> list[Job]:
        pipe = self._redis.pipeline(transaction=True)
        for job_id in job_ids:
            pipe.hgetall(self._key("job", job_id))
            pipe.hgetall(self._key("details", job_id))
        replies = pipe.execute()
        return [_job(fields, details) for fields, details in zip(replies[::2], replies[1::2]) if fields]

    def _retry_after(self) -> int:
        """Seconds until a slot likely opens: the median run time of recent fits."""
        recent = self._fetch(self._redis.zrevrange(self._key("state", SUCCEEDED), 0, 9))
        took = [job.finished - job.started for job in recent if job.started is not None and job.finished is not None]
        if not took:
            return DEFAULT_RETRY_AFTER_S
        low, high = RETRY_AFTER_RANGE_S
        return int(min(high, max(low, round(statistics.median(took)))))

    # ------------------------------------------------------------ API side
    def submit(self, spec: JobSpec, *, idempotency_key: str | None = None,
               max_queued: int | None = None) -> tuple[Job, bool]:
        job_id = uuid.uuid4().hex[:16]
        fields = {"model_id": spec.model_id, "options": json.dumps(spec.options), "mesh_file": spec.mesh_file,
                  "file_name": spec.file_name, "fingerprint": spec.fingerprint,
                  "max_attempts": str(spec.max_attempts)}
        answer = self._run(self._submit, job_id, idempotency_key or "", spec.fingerprint,
                           "" if max_queued is None else str(max_queued),
                           *(part for item in fields.items() for part in item))
        if answer[0] == "existing":
            existing_id, fingerprint = answer[1], answer[2]
            if fingerprint != spec.fingerprint:
                raise JobConflict("this Idempotency-Key was already used for a different request "
                                  f"(job {existing_id}); use a new key for a new job")
            return self.get(existing_id), False
        if answer[0] == "full":
            raise QueueFull(f"{answer[1]} jobs are already queued (the limit is {max_queued}); try again later",
                            retry_after_s=self._retry_after())
        return self.get(job_id), True

    def get(self, job_id: str) -> Job:
        found = self._fetch([job_id])
        if not found:
            raise JobNotFound(f"no job {job_id!r}")
        return found[0]

    def list(self, state: str | None = None, limit: int = 100) -> list[Job]:
        if state is not None and state not in STATES:
            raise ValueError(f"unknown job state {state!r}")
        if state is not None:
            return self._fetch(self._redis.zrevrange(self._key("state", state), 0, limit - 1))
        # Newest first across the states: the top ``limit`` of each, merged by seq.
        pipe = self._redis.pipeline(transaction=True)
        for each in STATES:
            pipe.zrevrange(self._key("state", each), 0, limit - 1, withscores=True)
        ranked = sorted((pair for pairs in pipe.execute() for pair in pairs), key=lambda pair: -pair[1])
        return self._fetch([job_id for job_id, _ in ranked[:limit]])

    def cancel(self, job_id: str) -> Job:
        answer = self._run(self._cancel, job_id)
        if answer[0] == "missing":
            raise JobNotFound(f"no job {job_id!r}")
        if answer[0] == "done":
            raise JobConflict(f"job {job_id} already {answer[1]}; only queued or running jobs can be cancelled")
        if answer[0] == "installing":
            raise JobConflict(f"job {job_id} is installing its finished model and can no longer be cancelled")
        return self.get(job_id)

    def counts(self) -> dict[str, int]:
        pipe = self._redis.pipeline(transaction=True)
        for state in STATES:
            pipe.zcard(self._key("state", state))
        return dict(zip(STATES, pipe.execute()))

    def claims(self, job_id: str | None = None) -> list[dict]:
        """The claim log (job_id, attempt, worker_id, claimed), oldest first."""
        log = [json.loads(entry) for entry in self._redis.lrange(self._key("claims"), 0, -1)]
        return [entry for entry in log if job_id is None or entry["job_id"] == job_id]

    # ------------------------------------------------------------ worker side
    def requeue_expired(self) -> list[str]:
        return list(self._run(self._requeue))

    def claim(self, worker_id: str, lease_s: float) -> tuple[Job, Lease] | None:
        answer = self._run(self._claim, worker_id, _number(lease_s))
        if not answer:
            return None
        job_id, attempt = answer[0], int(answer[1])
        return self.get(job_id), Lease(job_id, worker_id, attempt)

    def heartbeat(self, lease: Lease, lease_s: float) -> bool:
        return self._run_leased(self._heartbeat, lease, _number(lease_s))

    def update_progress(self, lease: Lease, lease_s: float, stage: str, progress: float, message: str,
                        details: dict | None = None) -> bool:
        return self._run_leased(self._progress, lease, _number(lease_s), stage,
                                _number(min(max(float(progress), 0.0), 1.0)), message, *_details_args(details))

    def begin_install(self, lease: Lease) -> bool:
        return self._run_leased(self._begin_install, lease)

    def complete(self, lease: Lease, details: dict | None = None) -> bool:
        return self._run_leased(self._complete, lease, *_details_args(details))

    def fail(self, lease: Lease, code: str, message: str, details: dict | None = None) -> bool:
        return self._run_leased(self._fail, lease, json.dumps({"code": code, "message": message}), message,
                                *_details_args(details))

    def release(self, lease: Lease, message: str) -> bool:
        return self._run_leased(self._release, lease, message)
