"""Web sessions: POST /api/v1/auth/login sets the session cookie, POST /api/v1/auth/logout ends it.

Both are public (app.PUBLIC_ROUTES): logging in is how a browser gets credentials. Login attempts are rate
limited per client address and case-folded username together (OWASP: throttle, never lock out because of
others): guesses from one place at one account slow down, while the owner, logging in from elsewhere, is not
locked out by them. The client address is the socket peer's, or X-Forwarded-For's from a trusted proxy only
(forwarded.py), so a client cannot escape its limit by writing that header itself.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from services.gateway.deps import GatewayDep
from services.gateway.errors import ApiError
from services.gateway.forms import read_form
from services.gateway.forwarded import origin_of, rate_limit_client
from services.gateway.state import Gateway

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])


class LoginRequest(BaseModel):
    username: str
    password: str


@router.post("/login", summary="Log in: sets the session cookie")
async def login(request: Request, gateway: GatewayDep):
    settings = gateway.settings
    credentials = await _login_credentials(request, gateway)
    identity = f"{rate_limit_client(origin_of(request))}|{credentials.username.casefold()}"
    await run_in_threadpool(
        gateway.limiter.hit, "logins", identity, settings.login_rate_limit, settings.login_rate_window_s
    )
    token, user = await run_in_threadpool(gateway.auth.login, credentials.username, credentials.password)
    response = JSONResponse(
        {
            "user": {"id": user.id, "username": user.username, "role": user.role},
            "idle_timeout_s": settings.session_idle_s,
        }
    )
    # No Max-Age: the server decides expiry (sliding); SameSite=Strict keeps other sites' forms out; Secure
    # whenever the browser reached us over HTTPS, so the cookie never travels in clear later.
    secure = settings.cookie_secure or origin_of(request).https
    response.set_cookie(settings.session_cookie, token, httponly=True, samesite="strict", secure=secure, path="/")
    return response


@router.post("/logout", status_code=204, response_class=Response, summary="Log out: ends the session")
async def logout(request: Request, gateway: GatewayDep):
    settings = gateway.settings
    token = request.cookies.get(settings.session_cookie)
    if token:
        await run_in_threadpool(gateway.auth.logout, token)
    response = Response(status_code=204)
    response.delete_cookie(settings.session_cookie, path="/")
    return response


async def _login_credentials(request: Request, gateway: Gateway) -> LoginRequest:
    """JSON (the web page) or a form (curl, the thesis's clients): one 400 naming username for either gone wrong."""
    content_type = request.headers.get("content-type", "")
    try:
        if content_type.startswith("application/json"):
            return LoginRequest.model_validate(await request.json())
        form = await read_form(request, gateway.settings)
        return LoginRequest(username=str(form.get("username") or ""), password=str(form.get("password") or ""))
    except (ValueError, TypeError) as error:
        raise ApiError(
            400, f"send JSON or a form with username and password ({str(error).splitlines()[0]})", field="username"
        ) from None
