"""Gallery and model endpoints for the web page and ML users: cities (box, outline, counts, versions, POIs),
an item's crop and thumbnail, the points inside a box (offline map), and images -> descriptors.

A city's `hull` is the convex hull of its gallery's item positions as a GeoJSON geometry ([lng, lat]): a
Polygon, or a LineString / Point when the items lie on one line / at one place; null when the store does not
describe the city (the router serves it, the gateway's store lacks it: the page falls back to `bbox`)."""

from __future__ import annotations

import time
from typing import Annotated

import grpc
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from services.gateway.deps import GatewayDep, current_principal
from services.gateway.errors import ApiError
from services.gateway.forms import multipart_body, values_and_files
from services.gateway.searching import read_uploads

router = APIRouter(dependencies=[Depends(current_principal)], tags=["gallery"])
MAX_POINTS = 50_000


@router.get(
    "/api/v1/cities", summary="Cities: bounding box, outline (hull), item count, versions, serving shards, POIs"
)
async def cities(gateway: GatewayDep, pois: bool = True):
    shards: dict[str, list[dict]] = {}
    router_error = None
    try:
        listed = await gateway.engine.router.list_shards(timeout_s=gateway.settings.ready_timeout_s)
        for s in listed.shards:
            bbox = {k: getattr(s.bbox, k) for k in ("min_lat", "min_lng", "max_lat", "max_lng")}
            shards.setdefault(s.city, []).append(
                {
                    "address": s.address,
                    "healthy": s.healthy,
                    "bbox": bbox,
                    "gallery_version": s.gallery_version,
                    "model_id": s.model_id,
                    "partition": s.partition,
                    "partitions": s.partitions or 1,
                }
            )
    except grpc.aio.AioRpcError as error:
        router_error = f"router: {error.code().name}"  # the store still describes the galleries

    def describe():
        entries = []
        for city in sorted(set(gateway.catalog.cities()) | set(shards)):
            try:
                entry = gateway.catalog.describe(city, pois)
            except ApiError:
                entry = {"city": city, "count": None, "version": None, "versions": [], "bbox": None, "hull": None}
            served = shards.get(city, [])
            entry["shards"] = served
            entry["serving_versions"] = sorted({s["gallery_version"] for s in served if s["gallery_version"]})
            if entry.get("bbox") is None and served:
                entry["bbox"] = served[0]["bbox"]
            entries.append(entry)
        return entries

    return {"cities": await run_in_threadpool(describe), "router_error": router_error}


@router.get("/api/v1/gallery/{city}/items/image", summary="A gallery item's image (its crop)")
async def item_image(city: str, gateway: GatewayDep, key: Annotated[str, Query(max_length=1024)]):
    data, media_type = await run_in_threadpool(gateway.catalog.image, city, key)
    return Response(data, media_type=media_type, headers={"Cache-Control": "private, max-age=86400"})


@router.get("/api/v1/gallery/{city}/items/thumbnail", summary="A gallery item's thumbnail (JPEG)")
async def item_thumbnail(
    city: str,
    gateway: GatewayDep,
    key: Annotated[str, Query(max_length=1024)],
    size: Annotated[int, Query(ge=16, le=1024)] = 256,
):
    data = await run_in_threadpool(gateway.catalog.thumbnail, city, key, size)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400"})


@router.get("/api/v1/gallery/points", summary="Gallery points inside a bounding box (for the offline map)")
async def points(
    gateway: GatewayDep,
    min_lat: Annotated[float, Query(ge=-90, le=90)],
    min_lng: Annotated[float, Query(ge=-180, le=180)],
    max_lat: Annotated[float, Query(ge=-90, le=90)],
    max_lng: Annotated[float, Query(ge=-180, le=180)],
    cities: Annotated[list[str] | None, Query()] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_POINTS)] = 10_000,
):
    if min_lat > max_lat:
        raise ApiError(400, f"min_lat {min_lat} is above max_lat {max_lat}", field="min_lat")
    if min_lng > max_lng:
        raise ApiError(
            400,
            f"min_lng {min_lng} is east of max_lng {max_lng} (boxes across ±180° are not supported)",
            field="min_lng",
        )
    catalog = gateway.catalog
    wanted = [c.strip() for entry in cities or [] for c in entry.split(",") if c.strip()] or catalog.cities()
    found, truncated = await run_in_threadpool(catalog.points, wanted, (min_lat, min_lng, max_lat, max_lng), limit)
    return {"points": found, "count": len(found), "truncated": truncated}


@router.post(
    "/api/v1/embed",
    summary="Images in (multipart `files`), descriptors and model id out",
    tags=["model"],
    openapi_extra=multipart_body("files", {}),
)
async def embed(request: Request, gateway: GatewayDep):
    _, files = await values_and_files(request, gateway.settings, ("files", "files[]", "file", "file[]"))
    uploads = await read_uploads(files, gateway.settings)
    started = time.perf_counter()
    embedding = await gateway.engine.embed(uploads)
    return {
        "model_id": embedding.model_id,
        "descriptor_dim": int(embedding.descriptors.shape[1]),
        "count": len(uploads),
        "descriptors": embedding.descriptors.tolist(),
        "names": [u.name for u in uploads],
        "exif_gps": [{"lat": g[0], "lng": g[1]} if g else None for g in embedding.exif_gps],
        "latency_ms": {"embed_ms": round((time.perf_counter() - started) * 1000, 2)},
    }
