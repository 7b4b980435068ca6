"""Reading forms: the upload limits on every parse, query string and form merged, files by field name, and the
OpenAPI description of a handler that parses its form itself. Shared by the routers, so none imports another.

Handlers parse the form themselves (rather than declaring Form/File parameters) to accept the thesis's
spellings: `file[]` or `files`, and any parameter in the query string or the form.
"""

from __future__ import annotations

from fastapi import Request
from starlette.exceptions import HTTPException

from services.gateway.config import GatewaySettings
from services.gateway.errors import ApiError
from services.gateway.querystring import lenient_query

FORM_TYPES = ("multipart/form-data", "application/x-www-form-urlencoded")
MAX_FORM_FIELDS = 200
MAX_PART_BYTES = 64 * 1024  # a form value (not a file): parameters are short


def is_form(request: Request) -> bool:
    return request.headers.get("content-type", "").lower().startswith(FORM_TYPES)


async def read_form(request: Request, settings: GatewaySettings):
    """The request's form, parsed once (Starlette caches it) under the upload limits.

    Starlette refuses a form past its own limits (files, fields, part size) or one it cannot parse (a part header
    line over python-multipart's 4 KiB, such as a very long file name) with a bare 400; it is said again here
    with the field it concerns, in the same words as our own limits."""
    try:
        return await request.form(
            max_files=max(settings.max_files_per_request, settings.max_sequence_files),
            max_fields=MAX_FORM_FIELDS,
            max_part_size=MAX_PART_BYTES,
        )
    except HTTPException as error:
        if error.status_code != 400:  # 413 from the size limit passes through as it is
            raise
        detail = str(error.detail)
        if detail.startswith("Too many files"):
            raise too_many_files(settings) from None
        if detail.startswith("Too many fields"):
            raise ApiError(400, f"more than {MAX_FORM_FIELDS} form fields", field="form") from None
        if "maximum size" in detail:
            raise ApiError(
                400, f"a form field (not a file) is larger than {MAX_PART_BYTES} bytes", field="form"
            ) from None
        raise ApiError(
            400,
            f"the multipart form cannot be read ({detail}): malformed, or a part header such as a file name "
            "longer than 4 KiB",
            field="form",
        ) from None


def too_many_files(settings: GatewaySettings) -> ApiError:
    """Both limits, since the form is read before its parameters say whether it is a sequence."""
    limit, frames = settings.max_files_per_request, settings.max_sequence_files
    return ApiError(400, f"too many files: at most {limit} per request ({frames} with sequence=true)", field="files")


async def values_and_files(
    request: Request, settings: GatewaySettings, file_fields: tuple[str, ...]
) -> tuple[dict, list]:
    """(name -> values from the query string then the form, [(field, upload)]); 415 unless it is a form."""
    if not is_form(request):
        raise ApiError(415, f"send the images as multipart/form-data (fields {', '.join(file_fields)})", field="files")
    form = await read_form(request, settings)
    values = {name: list(found) for name, found in lenient_query(request).items()}
    files = []
    for name, value in form.multi_items():
        if isinstance(value, str):
            values.setdefault(name, []).append(value)  # appended after the query string's: the form wins
        elif name in file_fields:
            files.append((name, value))
        else:
            raise ApiError(400, f"unexpected file field {name!r}; allowed: {', '.join(file_fields)}", field=name)
    return values, files


def multipart_body(file_field: str, extra: dict[str, tuple]) -> dict:
    """OpenAPI requestBody for a handler that parses the form itself (to accept the thesis's spellings)."""
    properties = {file_field: {"type": "array", "items": {"type": "string", "format": "binary"}}}
    # (kind, description) or (kind, description, allowed values)
    for name, (kind, text, *allowed) in extra.items():
        properties[name] = {"type": kind, "description": text, **({"enum": list(allowed[0])} if allowed else {})}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "required": [file_field], "properties": properties}
                }
            },
        }
    }
