"""HTTP API of the query service (FastAPI)."""

from .app import create_app

__all__ = ["create_app"]
