"""The thesis's curl command (appendix B), run verbatim but for host, key and file, by the real curl binary
against a real uvicorn server: `--form` with a hand-set x-www-form-urlencoded type, and `?apiKey=` glued on
after `num_predictions=10?`. Also the v1 curl example of services/gateway/README.md."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from tests.support.gateway import FakeClock, gateway_settings, serve_app

pytestmark = pytest.mark.skipif(shutil.which("curl") is None, reason="needs the curl binary")


@pytest.fixture
def served(gateway_cluster, tmp_path):
    from services.gateway.app import create_app

    settings = gateway_settings(
        gateway_cluster, f"sqlite:///{tmp_path / 'curl.db'}", tmp_path, max_request_bytes=20_000_000
    )
    app = create_app(settings, clock=FakeClock())
    with serve_app(app, settings) as base:
        gateway = app.state.gateway
        with gateway.database.session() as db:
            user = gateway.auth.create_user(db, "thesis-user", "a long password")
            _, key = gateway.auth.create_key(db, user.id, "curl")
            uid = user.id
        yield base, uid, key


def test_the_thesis_curl_command_works_verbatim(served, gateway_cluster):
    base, uid, key = served
    _, path = gateway_cluster.items["turin"][4]
    command = (
        f"curl --location --request POST '{base}/api/v1/searchengine/search/uploadAndProcessSet?center_lat=&"
        f"center_lng=&radius=50000&precision=0&uid={uid}&tot_q=7&num_predictions=10?apiKey={key}' "
        f"--header 'Content-Type: application/x-www-form-urlencoded' --form 'file[]=@{path}'"
    )
    result = subprocess.run(
        ["bash", "-c", command + " --silent --show-error --write-out '\\n%{http_code}'"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    body, status = result.stdout.rsplit("\n", 1)
    assert status == "200", body
    [entry] = json.loads(body)
    assert len(entry["predictions"]) == 10 and entry["query"]["id"] == 0
    assert entry["predictions"][0]["pano_id"] == gateway_cluster.items["turin"][4][0]["pano_id"]


def test_the_v1_curl_example_works(served, gateway_cluster):
    base, _, key = served
    _, path = gateway_cluster.items["milan"][1]
    command = (
        f"curl -s -H 'X-API-Key: {key}' -F 'files=@{path}' -F num_preds_per_query=3 -F precision=5 "
        f"-F center_lat=45.46 -F center_lng=9.19 -F radius=2000 {base}/api/v1/search"
    )
    body = json.loads(subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=60).stdout)
    [entry] = body["results"]
    assert [p["rank"] for p in entry["predictions"]] == [1, 2, 3] and entry["coverage"]["asked"] == ["milan"]
