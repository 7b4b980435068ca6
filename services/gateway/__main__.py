"""python -m services.gateway [--config PATH] [serve | migrate | create-admin --username NAME [--password-stdin]]

serve (default)  settings from VPR_GATEWAY_* variables over the configuration file's [gateway] and [tls]
                 (--config or VPR_CONFIG), JSON logs, HTTP on host:port until SIGTERM.
migrate          upgrade the database to the newest schema and exit.
create-admin     create an admin. Without --password-stdin a password is generated and printed to this
                 terminal (stdout) once; it never goes to a log.

Exit status: 0 on success, 2 for invalid settings or arguments, 1 when create-admin fails (e.g. the
user exists).
"""

from __future__ import annotations

import argparse
import logging
import secrets
import sys

import uvicorn

from services.gateway.app import create_app
from services.gateway.auth import Authenticator, Passwords
from services.gateway.config import GatewaySettings
from services.gateway.db import Database, migrate
from services.gateway.errors import ApiError
from services.gateway.state import utc_now
from services.runtime import configure_logging
from services.settings import add_config_argument, settings_or_exit

log = logging.getLogger("services.gateway")


def uvicorn_config(app, settings) -> uvicorn.Config:
    """How the gateway is served (the tests serve it the same way)."""
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        # uvicorn's own access log prints the raw query string (apiKey included): ours redacts it instead.
        access_log=False,
        log_config=None,
        # uvicorn would believe X-Forwarded-For from 127.0.0.1 and rewrite the client before our middleware
        # sees the socket peer; VPR_GATEWAY_TRUSTED_PROXIES is the one place that decides (forwarded.py).
        proxy_headers=False,
        timeout_graceful_shutdown=10,
    )


def serve(settings) -> None:
    uvicorn.Server(uvicorn_config(create_app(settings), settings)).run()


def create_admin(settings, username: str, password_from_stdin: bool) -> int:
    password = sys.stdin.readline().rstrip("\n") if password_from_stdin else secrets.token_urlsafe(18)
    database = Database.connect(settings.database_url)
    try:
        migrate(database.engine)
        authenticator = Authenticator(database, settings, utc_now, Passwords(settings))
        with database.session() as db:
            user = authenticator.create_user(db, username, password, "admin")
            user_id = user.id
    except ApiError as error:
        print(f"create-admin: {error.field + ': ' if error.field else ''}{error.message}", file=sys.stderr)
        return 1
    finally:
        database.dispose()
    print(f"created admin {username!r} (id {user_id})")
    if not password_from_stdin:
        print(f"password: {password}")  # to the terminal only; shown once
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.gateway", description=__doc__.splitlines()[0])
    add_config_argument(parser)
    commands = parser.add_subparsers(dest="command")
    commands.add_parser("serve", help="serve HTTP (default)")
    commands.add_parser("migrate", help="upgrade the database schema to head")
    admin = commands.add_parser("create-admin", help="create an admin user")
    admin.add_argument("--username", required=True)
    admin.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    args = parser.parse_args(argv)
    settings = settings_or_exit(GatewaySettings, args.config)
    configure_logging(settings.log_level)
    if args.command == "create-admin":
        return create_admin(settings, args.username, args.password_stdin)
    if args.command == "migrate":
        database = Database.connect(settings.database_url)
        migrate(database.engine)
        database.dispose()
        return 0
    serve(settings)
    return 0


if __name__ == "__main__":
    sys.exit(main())
