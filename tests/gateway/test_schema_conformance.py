"""The OpenAPI schema tells the truth: schemathesis, with all its checks, calls every operation of a real gateway
(uvicorn on loopback, SQLite) with a bounded number of generated cases, as a user and as an admin, plus boundary
values for every integer path parameter (0, 2^31-1, 2^31, 2^63 and 99999999999999999999).

A failure here means the schema and the code disagree: fix the schema (or the code), never the checks.
VPR_SCHEMA_EXAMPLES sets the generated cases per operation and caller (default 6, which keeps the test near a minute).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import schemathesis
import sqlalchemy as sa
from hypothesis import HealthCheck, given, settings
from hypothesis import Phase as HypothesisPhase
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import CHECKS, load_all_checks

from tests.support.gateway import FakeClock, gateway_settings, serve_app

EXAMPLES = int(os.environ.get("VPR_SCHEMA_EXAMPLES", "6"))
BOUNDARY_IDS = (0, 2**31 - 1, 2**31, 2**63, 99999999999999999999)
# Checks that cannot hold for one named operation, with the reason; empty: every check holds everywhere.
# positive_data_acceptance (a schema-valid request must be accepted) cannot hold where validity is more than a
# JSON Schema can say: an upload's bytes must decode as an image (schemathesis sends arbitrary binary), and a
# bounding box needs min <= max across two parameters. Every other check still runs on these operations.
NOT_AN_IMAGE = {"positive_data_acceptance"}
EXCLUDED: dict[tuple[str, str], set[str]] = {
    ("POST", "/api/v1/search"): NOT_AN_IMAGE,
    ("POST", "/api/v1/searchengine/search/uploadAndProcessSet"): NOT_AN_IMAGE,
    ("POST", "/api/v1/embed"): NOT_AN_IMAGE,
    ("GET", "/api/v1/gallery/points"): {"positive_data_acceptance"},  # min_lat <= max_lat, min_lng <= max_lng
}
# Ids the generated cases hit most (1, 2, ...) stay clear of the callers' own rows, so that a generated
# DELETE or disable never removes the caller in the middle of the run.
FIRST_ID = 1_000_000


@pytest.fixture(scope="module")
def served(gateway_cluster, tmp_path_factory):
    from services.gateway.app import create_app

    root = tmp_path_factory.mktemp("schema")
    settings = gateway_settings(gateway_cluster, f"sqlite:///{root / 'schema.db'}", root / "storage")
    app = create_app(settings, clock=FakeClock())
    with serve_app(app, settings) as base:
        gateway = app.state.gateway
        with gateway.database.session() as db:
            gateway.auth.create_user(db, "placeholder", "a long placeholder password")
        with gateway.database.engine.begin() as conn:
            conn.execute(sa.text("UPDATE gateway_users SET id = :id WHERE username = 'placeholder'"), {"id": FIRST_ID})
        with gateway.database.session() as db:
            gateway.auth.create_key(db, FIRST_ID, "placeholder")
        with gateway.database.engine.begin() as conn:
            conn.execute(sa.text("UPDATE gateway_api_keys SET id = :id"), {"id": FIRST_ID})
        keys = {}
        with gateway.database.session() as db:
            for role in ("user", "admin"):
                user = gateway.auth.create_user(db, f"schema-{role}", "a long schema password", role)
                _, keys[role] = gateway.auth.create_key(db, user.id, "schema")
        yield base, keys


def _checks():
    load_all_checks()
    return list(CHECKS.get_all())


@pytest.mark.parametrize("role", ["user", "admin"])
def test_the_schema_describes_what_every_operation_answers(served, role):
    import requests

    base, keys = served
    schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
    headers = {"X-API-Key": keys[role]}
    checks = _checks()
    failures = []
    session = requests.Session()
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 25
    for operation in operations:
        names = EXCLUDED.get((operation.method.upper(), operation.path), set())
        excluded = [check for check in checks if check.__name__ in names]

        @given(case=st.one_of(operation.as_strategy(mode) for mode in GenerationMode))
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            derandomize=True,
            phases=[HypothesisPhase.explicit, HypothesisPhase.generate],
            suppress_health_check=list(HealthCheck),
        )
        def generated(case):
            case.call_and_validate(
                base_url=base, session=session, headers=headers, checks=checks, excluded_checks=excluded, timeout=30
            )

        try:
            generated()
        except (Exception, BaseExceptionGroup) as error:  # noqa: BLE001 - collect every operation's failure, then fail once
            failures.append(f"{operation.method.upper()} {operation.path}: {error}")

        integer_params = [
            p.name for p in operation.path_parameters if (p.definition.get("schema") or {}).get("type") == "integer"
        ]
        for value in BOUNDARY_IDS if integer_params else ():
            case = operation.Case(path_parameters={name: value for name in integer_params})
            try:
                case.call_and_validate(
                    base_url=base, session=session, headers=headers, checks=checks, excluded_checks=excluded, timeout=30
                )
            except (Exception, BaseExceptionGroup) as error:  # noqa: BLE001
                failures.append(f"{operation.method.upper()} {operation.path} with id {value}: {error}")
    assert not failures, "\n\n".join(failures)


def _config(path: Path) -> Path:
    """EXCLUDED as schemathesis.toml `[[operations]]` entries, for the CLI's run."""
    lines = []
    for (method, route), names in EXCLUDED.items():
        lines += ["[[operations]]", f'include-path = "{route}"', f'include-method = "{method}"']
        lines += [f"checks.{name}.enabled = false" for name in sorted(names)]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


@pytest.mark.parametrize("role", ["user", "admin"])
def test_the_schema_holds_in_every_schemathesis_phase(served, role, tmp_path):
    """The CLI's own run (`st run`), for what the cases above cannot reach: the examples, the coverage phase
    (boundary values, every undeclared method: 405 and its Allow header, OPTIONS) and the stateful phase. Every
    check runs (schemathesis 4's default; `--checks all` would also override EXCLUDED's per-operation entries)."""
    base, keys = served
    st = Path(sys.executable).with_name("st")
    command = [
        str(st),
        "--config-file",
        str(_config(tmp_path / "schemathesis.toml")),
        "run",
        f"{base}/openapi.json",
        "--phases",
        "examples,coverage,fuzzing,stateful",
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        "1",
        "--request-timeout",
        "30",
        "--header",
        f"X-API-Key: {keys[role]}",
        "--max-failures",
        "100",
    ]
    result = subprocess.run(
        command, capture_output=True, text=True, timeout=300, cwd=tmp_path, env={**os.environ, "NO_COLOR": "1"}
    )
    assert result.returncode == 0, result.stdout[-20000:] + result.stderr[-2000:]
