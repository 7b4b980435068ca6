"""The access log never holds a secret, however a hostile or sloppy client spells the parameter's name (issue
#13): names are read percent-decoded, in any case, in the query string and in a form. Runs on every database."""

from __future__ import annotations

import logging

import pytest

ACCESS = "services.gateway.access"
# Every spelling auth.is_key_field accepts (any ASCII case), and api_key, which it does not read but a client
# may still send a key under.
KEY_NAMES = ("apiKey", "APIKey", "apikey", "APIKEY", "aPiKeY", "api_key")


def encodings(name: str) -> list[str]:
    """`name` with each one character percent-encoded, then all of them, in upper- and lower-case hex."""
    variants = []
    for hex_case in (str.upper, str.lower):
        for index, character in enumerate(name):
            variants.append(name[:index] + hex_case(f"%{ord(character):02X}") + name[index + 1 :])
        variants.append("".join(hex_case(f"%{ord(c):02X}") for c in name))
    return variants


def test_encodings_cover_every_character_and_both_hex_cases():
    assert encodings("aK")[:3] == ["%61K", "a%4B", "%61%4B"] and encodings("aK")[3:] == ["%61K", "a%4b", "%61%4b"]


def access_lines(caplog) -> list[str]:
    return [record.getMessage() for record in caplog.records if record.name == ACCESS]


def test_a_key_under_any_encoded_name_is_redacted_in_the_query_string(gw, caplog):
    user = gw.user()
    with caplog.at_level(logging.INFO, logger=ACCESS):
        for name in KEY_NAMES:
            for spelling in (name, *encodings(name)):
                response = gw.client.get(f"/api/v1/me?x=1&{spelling}={user.key}")
                # The parser decodes the name: every spelling of apiKey authenticates; api_key is not read.
                assert response.status_code == (401 if name == "api_key" else 200), (spelling, response.text)
    lines = access_lines(caplog)
    assert len(lines) == sum(1 + len(encodings(name)) for name in KEY_NAMES)
    assert not [line for line in lines if user.key in line]
    assert all('"query": "x=1&' in line and "[REDACTED]" in line for line in lines)


def test_a_key_under_any_encoded_name_is_read_from_a_form_and_never_logged(gw, caplog):
    user = gw.user()
    with caplog.at_level(logging.INFO, logger=ACCESS):
        for name in ("apiKey", "APIKey", "aPiKeY"):
            for spelling in (name, *encodings(name)):
                # A urlencoded form, written by hand so the name goes out encoded exactly as spelled.
                response = gw.client.post(
                    "/api/v1/search",
                    content=f"{spelling}={user.key}&precision=1".encode(),
                    headers={"Content-Type": "application/x-www-form-urlencoded"},
                )
                # Authenticated (not 401): then refused for carrying no image.
                assert response.status_code == 400 and response.json()["error"]["field"] == "files", spelling
    lines = access_lines(caplog)
    assert lines and not [line for line in lines if user.key in line]


def test_passwords_tokens_and_secrets_in_a_query_string_are_redacted(gw, caplog):
    with caplog.at_level(logging.INFO, logger=ACCESS):
        for name in ("password", "new_password", "token", "access_token", "client_secret"):
            for spelling in (name, name.upper(), *encodings(name)[:: max(1, len(name) // 3)]):
                gw.client.get(f"/healthz?{spelling}=hunter2-{name}")
    lines = access_lines(caplog)
    assert lines and not [line for line in lines if "hunter2" in line]


@pytest.mark.parametrize(
    "spelling",
    [
        "api%254Bey",  # encoded twice: decoded once it reads api%4Bey, not apiKey
        "api%25%34%42ey",
        "api%E2%84%AAey",  # the Kelvin sign, which str.lower() folds to k
        "api%20Key",
        "apiKey%00",
    ],
)
def test_a_name_that_only_resembles_apikey_does_not_authenticate_and_its_key_is_still_hidden(gw, caplog, spelling):
    user = gw.user()
    with caplog.at_level(logging.INFO, logger=ACCESS):
        response = gw.client.get(f"/api/v1/me?{spelling}={user.key}")
    assert response.status_code == 401, response.text
    lines = access_lines(caplog)
    assert lines and not [line for line in lines if user.key in line]


def test_the_logged_query_is_the_decoded_reading_with_the_secret_replaced():
    from services.gateway.redaction import redact_query

    key = "vpr_0123abcd_" + "k" * 43
    assert redact_query(f"radius=50&num_predictions=10?api%4Bey={key}") == (
        "radius=50&num_predictions=10&apiKey=[REDACTED]"
    )
    assert redact_query(f"note=a%20b&other={key}") == "note=a%20b&other=[REDACTED]"
    assert redact_query("") == ""
