"""FastAPI dependencies, used as ``Annotated[..., Depends(...)]`` aliases in the routes.

They are ``async def`` on purpose: FastAPI runs a plain ``def`` dependency in the threadpool,
and four thread hand-offs per request cost more than the lookups themselves.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from dmin.service.errors import APIError
from dmin.service.pipeline import Pipeline
from dmin.service.settings import Settings
from dmin.service.state import ServiceState
from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

_bearer = HTTPBearer(auto_error=False, description="DMIN_API_TOKEN, when the server sets one")


async def get_state(request: Request) -> ServiceState:
    return request.app.state.dmin


State = Annotated[ServiceState, Depends(get_state)]


async def get_settings(state: State) -> Settings:
    return state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


async def get_pipeline(state: State) -> Pipeline:
    if not state.ready or state.pipeline is None:
        raise APIError(503, "not_ready", state.load_error or "the models are still loading; retry shortly")
    return state.pipeline


PipelineDep = Annotated[Pipeline, Depends(get_pipeline)]


async def require_token(
    settings: SettingsDep, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """With DMIN_API_TOKEN set, ``Authorization: Bearer <token>`` is required (constant-time compare)."""
    token = settings.api_token
    if token is None:
        return
    given = creds.credentials if creds is not None and creds.scheme.lower() == "bearer" else ""
    if not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise APIError(
            401,
            "unauthorized",
            "missing or wrong bearer token (Authorization: Bearer <DMIN_API_TOKEN>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Depends(require_token)
