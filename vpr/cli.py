"""`vpr`: the command line, a thin layer over vpr.api.VPR. Errors print one clear line and exit 2."""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path

import click
from tqdm import tqdm

from services.config import CliSettings, check_file, effective_toml
from services.settings import CONFIG_ENV, DescriptorSettings, SettingsError, load_settings
from vpr.api import VPR, dump_json
from vpr.cluster.remote import RemoteEmbedder
from vpr.demo import build_demo, check_demo, serve_prompt
from vpr.errors import InputError, VPRError
from vpr.gallery.index import APPROXIMATE_FROM, AUTO, INDEX_TYPES
from vpr.gallery.partitions import MAX_PARTITIONS
from vpr.ingest.http_source import fetch_http_panoramas
from vpr.models.checkpoints import save_checkpoint
from vpr.multiscale import descriptor_model_id
from vpr.pixels import PIXEL_MODES
from vpr.refresh import GallerySource, write_source
from vpr.sdk import Client, GatewayError
from vpr.sequence import (
    DEFAULT_LENGTH,
    DEFAULT_MAX_SPEED,
    DEFAULT_MIN_SPEED,
    DEFAULT_PIXEL_WEIGHT,
    DEFAULT_PIXELS,
    MAX_LENGTH,
    SequenceOptions,
)
from vpr.training import TrainingSet, TrainSettings
from vpr.training import train as train_model
from vpr.training.augment import Augmentation
from vpr.training.compact import COMPACT_DIM, COMPACT_SEEDS, COMPACT_WHITEN, fit_compact
from vpr.training.hardware import DEVICES
from vpr.training.synthetic_data import FIRST_TRAINING_SEED, training_cities, training_city
from vpr.voting import RANKINGS


def _center(value: str | None) -> tuple[float, float] | None:
    if not value:
        return None
    try:
        lat, lng = (float(part) for part in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not LAT,LNG (e.g. 45.07,7.68)", param_hint="--center") from None
    return lat, lng


# The option each [descriptor] key of the configuration file sets (the [cli] keys are the options' names).
_DESCRIPTOR_OPTIONS = {
    "model_name": "model",
    "checkpoint": "checkpoint",
    "long_sides": "long_sides",
    "engine": "engine",
}


def _option_text(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _config_defaults(ctx, param, path):
    """--config: the file's [cli] and [descriptor] values become the options' defaults, so that the command line
    and the environment, which click reads first, override them, as in every tier. The whole file is checked:
    a typo in any section stops the CLI as it would stop that tier."""
    if not path:
        return path
    sections = check_file(path).sections
    cli, descriptor = load_settings(CliSettings, path), load_settings(DescriptorSettings, path)
    defaults = {key: _option_text(getattr(cli, key)) for key in sections.get("cli", {})}
    for key in sections.get("descriptor", {}):
        if key in _DESCRIPTOR_OPTIONS:
            defaults[_DESCRIPTOR_OPTIONS[key]] = _option_text(getattr(descriptor, key))
    ctx.default_map = {**(ctx.default_map or {}), **defaults}
    return path


@click.group()
@click.option(
    "--config",
    envvar=CONFIG_ENV,
    type=click.Path(dir_okay=False),
    is_eager=True,
    callback=_config_defaults,
    help=f"Configuration file (TOML) of the cluster and the CLI, as every tier reads it (env {CONFIG_ENV}); "
    "its [cli] and [descriptor] values are defaults that options and the environment override.",
)
@click.option(
    "--store",
    envvar="VPR_STORE",
    default=str(CliSettings.model_fields["store"].default),
    show_default=True,
    help="Gallery store folder (env VPR_STORE).",
)
@click.option("--model", envvar="VPR_MODEL", default=None, help="Model name (default lite0-gem; env VPR_MODEL).")
@click.option("--checkpoint", envvar="VPR_CHECKPOINT", default=None, help="Checkpoint file for the model.")
@click.option(
    "--long-sides",
    envvar="VPR_LONG_SIDES",
    default=None,
    help="Scales of the multi-scale descriptor, e.g. 320,512 (the default, as the cluster's embedders); "
    "'' for the model's input size only (env VPR_LONG_SIDES).",
)
@click.option(
    "--engine",
    envvar="VPR_ENGINE",
    type=click.Choice(["torch", "onnxruntime"]),
    default="torch",
    show_default=True,
    help="Forward passes in eager torch or ONNX Runtime (exported once into the store).",
)
@click.option(
    "--embedder",
    envvar="VPR_EMBEDDER_ADDR",
    default=None,
    help="Embed through these embedder replicas (host:port[,host:port]) instead of in process.",
)
@click.option(
    "--router",
    envvar="VPR_ROUTER_ADDR",
    default=None,
    help="Search through this router (host:port); builds wait until its shards serve the new version.",
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.pass_context
def cli(ctx, config, store, model, checkpoint, long_sides, engine, embedder, router, quiet):
    """Visual place recognition: build city galleries, search photos, evaluate, run the demo."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not quiet:  # an approximate index's training and filling: no bar, but minutes to an hour of work
        logging.getLogger("vpr.gallery.index").setLevel(logging.INFO)
    if ctx.invoked_subcommand == "config":
        return  # describes the configuration: nothing to open
    if router and not embedder:
        raise click.UsageError("--router needs --embedder: the cluster embeds the queries too")
    remote = None
    if embedder:
        remote = ctx.with_resource(RemoteEmbedder(embedder))
    try:
        ctx.obj = VPR(
            store,
            model=model,
            checkpoint=checkpoint,
            progress=not quiet,
            embedder=remote,
            router=router,
            long_sides=long_sides,
            engine=engine,
        )
    except InputError as error:
        raise click.BadParameter(error.message, param_hint="--long-sides") from None


@cli.command()
@click.argument("metadata", type=click.Path())
@click.option("--out", required=True, type=click.Path(), help="Folder for crops/, bands/ and crops.csv.")
@click.option("--city", default=None, help="City when the metadata has no city column.")
@click.pass_obj
def crop(api: VPR, metadata, out, city):
    """Cut panoramas (CSV/JSON metadata) into 7 gnomonic crops each."""
    records = api.crop(metadata, out, city)
    click.echo(f"{len(records)} crops written to {Path(out) / 'crops.csv'}")


@cli.group()
def ingest():
    """Fetch panoramas into a local folder (panoramas/ + panoramas.csv)."""


@ingest.command("http")
@click.option("--ids-file", required=True, type=click.Path(exists=True), help="One pano id per line.")
@click.option("--metadata-url", required=True, help="URL template with {pano_id}, returning JSON.")
@click.option("--image-url", required=True, help="URL template with {pano_id}, returning the panorama.")
@click.option("--out", required=True, type=click.Path())
@click.option("--city", default=None)
@click.option("--workers", default=4, show_default=True)
@click.option("--rate", default=20.0, show_default=True, help="Max requests per second, all workers together.")
@click.pass_obj
def ingest_http(api: VPR, ids_file, metadata_url, image_url, out, city, workers, rate):
    """Fetch from a Street-View-like HTTP source; resumes where a killed run stopped."""
    ids = [line.strip() for line in Path(ids_file).read_text().splitlines() if line.strip()]
    summary = fetch_http_panoramas(
        ids, metadata_url, image_url, out, city=city, workers=workers, max_requests_per_s=rate, progress=api.progress
    )
    click.echo(dump_json(dataclasses.asdict(summary)))
    if summary.failed:
        sys.exit(1)


@cli.group()
def gallery():
    """Build, update, inspect and roll back per-city galleries."""


def _build_options(command):
    for option in reversed(
        [
            click.argument("city"),
            click.argument("source", type=click.Path()),
            click.option("--panoramas", "as_panoramas", is_flag=True, help="SOURCE is panorama metadata: crop first."),
            click.option(
                "--pois", type=click.Path(), default=None, help="name,lat,lng,kind CSV of points of interest."
            ),
            click.option(
                "--index",
                "index_type",
                type=click.Choice((*INDEX_TYPES, AUTO)),
                default=AUTO,
                show_default=True,
                help="auto: exact search up to --approximate-from crops, IVF-PQ from there.",
            ),
            click.option(
                "--approximate-from",
                type=click.IntRange(min=1),
                default=APPROXIMATE_FROM,
                envvar="VPR_APPROXIMATE_FROM",
                show_default=True,
                help="Crops from which --index auto uses IVF-PQ.",
            ),
            click.option(
                "--partitions",
                type=click.IntRange(min=1, max=MAX_PARTITIONS),
                default=None,
                help="Split CITY into this many partitions, one shard each (default: as it is, else 1).",
            ),
            click.option(
                "--rebuild",
                is_flag=True,
                help="Embed every item again (an update under another model id needs it).",
            ),
        ]
    ):
        command = option(command)
    return command


def _build(api: VPR, city, source, as_panoramas, pois, index_type, approximate_from, partitions, rebuild, add):
    kwargs = {"panoramas": source} if as_panoramas else {"images": source}
    api.store.approximate_from = approximate_from
    report = api.build(
        city, pois=pois, index_type=index_type, add=add, partitions=partitions, rebuild=rebuild, **kwargs
    )
    click.echo(dump_json(dataclasses.asdict(report)))


@gallery.command("build")
@_build_options
@click.pass_obj
def gallery_build(api, city, source, as_panoramas, pois, index_type, approximate_from, partitions, rebuild):
    """Publish a version of CITY holding exactly SOURCE's items (unchanged ones are not re-embedded)."""
    _build(api, city, source, as_panoramas, pois, index_type, approximate_from, partitions, rebuild, add=False)


@gallery.command("update")
@_build_options
@click.pass_obj
def gallery_update(api, city, source, as_panoramas, pois, index_type, approximate_from, partitions, rebuild):
    """Publish a version of CITY with SOURCE's items added to the current ones (of the same model id)."""
    _build(api, city, source, as_panoramas, pois, index_type, approximate_from, partitions, rebuild, add=True)


@gallery.command("split")
@click.argument("city")
@click.argument("partitions", type=click.IntRange(min=1, max=MAX_PARTITIONS))
@click.pass_obj
def gallery_split(api: VPR, city, partitions):
    """Publish CITY's current items again, split into PARTITIONS (1 joins them), one shard each; nothing
    is re-embedded."""
    version = api.store.revise(city, partitions=partitions)
    click.echo(dump_json({"city": city, "version": version, "partitions": api.store.manifest(city).get("partitions")}))


@gallery.command("remove")
@click.argument("city")
@click.argument("items", nargs=-1, required=True)
@click.pass_obj
def gallery_remove(api: VPR, city, items):
    """Publish a version of CITY without ITEMS (item keys or pano ids)."""
    click.echo(dump_json(dataclasses.asdict(api.remove(city, items))))


@gallery.command("info")
@click.argument("city", required=False)
@click.pass_obj
def gallery_info(api: VPR, city):
    """Manifest of the published version of CITY (or of every city)."""
    click.echo(dump_json(api.info(city)))


@gallery.command("rollback")
@click.argument("city")
@click.argument("version")
@click.pass_obj
def gallery_rollback(api: VPR, city, version):
    """Publish an earlier, still kept VERSION of CITY again."""
    api.rollback(city, version)
    click.echo(f"{city} now serves {version}")


@gallery.command("gc")
@click.argument("city")
@click.option("--keep", default=None, type=int, help="Versions to keep (default 3).")
@click.pass_obj
def gallery_gc(api: VPR, city, keep):
    """Delete old versions of CITY, keeping the newest ones and the published one."""
    click.echo(dump_json({"deleted": api.gc(city, keep)}))


@gallery.command("source")
@click.argument("city")
@click.option("--ids", required=True, help="URL or file listing the source's panoramas: pano_id[,date] per line.")
@click.option("--metadata-url", required=True, help="URL template with {pano_id}, returning JSON.")
@click.option("--image-url", required=True, help="URL template with {pano_id}, returning the panorama.")
@click.option("--workers", default=4, show_default=True)
@click.option("--rate", default=20.0, show_default=True, help="Max requests per second, all workers together.")
@click.pass_obj
def gallery_source(api: VPR, city, ids, metadata_url, image_url, workers, rate):
    """Store where CITY's panoramas come from, for `gallery refresh`."""
    source = GallerySource(ids, metadata_url, image_url, workers=workers, rate=rate)
    path = write_source(api.store, city, source)
    click.echo(f"{city}'s source written to {path}")


@gallery.command("refresh")
@click.argument("city")
@click.option(
    "--every", type=click.FloatRange(min=1), default=None, help="Refresh again every this many seconds, until stopped."
)
@click.pass_obj
def gallery_refresh(api: VPR, city, every):
    """Ingest what is new in CITY's source, embed only that, publish it; newer captures replace older ones."""
    while True:
        try:
            report = api.refresh(city)
        except VPRError as error:
            if every is None:
                raise
            click.echo(f"refresh of {city} failed: {error}; again in {every:g} s", err=True)
        else:
            click.echo(dump_json(dataclasses.asdict(report)))
            if every is None:
                sys.exit(1 if report.failed else 0)
        time.sleep(every)


@cli.command()
@click.argument("images", nargs=-1, required=True, type=click.Path())
@click.option("-k", "--top-k", "k", default=5, show_default=True)
@click.option("--center", default=None, help="LAT,LNG of the search circle.")
@click.option("--radius-m", type=float, default=None, help="Radius of the search circle in metres.")
@click.option("--city", "cities", multiple=True, help="Only these cities (repeatable).")
@click.option("--precision", default=5, show_default=True, type=click.IntRange(0, 5))
@click.option("--format", "output", type=click.Choice(["table", "json"]), default="table", show_default=True)
@click.option(
    "--gateway",
    envvar="VPR_GATEWAY_URL",
    default=None,
    help="Search through a remote gateway (http://host:port) with the Python SDK.",
)
@click.option("--api-key", envvar="VPR_API_KEY", default=None, help="API key for --gateway (env VPR_API_KEY).")
@click.option(
    "--rerank/--no-rerank",
    default=False,
    show_default=True,
    help="Re-rank the top 20 candidates by spatial verification of local features.",
)
@click.option(
    "--sequence",
    is_flag=True,
    default=False,
    help="IMAGES are the ordered frames of one drive or video: search them as a sequence (vpr.sequence).",
)
@click.option(
    "--sequence-length",
    type=click.IntRange(1, MAX_LENGTH),
    default=DEFAULT_LENGTH,
    show_default=True,
    help="Frames per window: each frame is scored by the line through it and the frames before it.",
)
@click.option(
    "--speeds",
    default=f"{DEFAULT_MIN_SPEED:g},{DEFAULT_MAX_SPEED:g}",
    show_default=True,
    help="MIN,MAX gallery places per query frame the line search follows.",
)
@click.option(
    "--pixels",
    type=click.Choice(PIXEL_MODES),
    default=DEFAULT_PIXELS,
    show_default=True,
    help="Raw-pixel differences for tiny frames (long side ≤ 128 px) against a gallery of tiny images (auto).",
)
@click.option(
    "--pixel-weight",
    type=float,
    default=DEFAULT_PIXEL_WEIGHT,
    show_default=True,
    help="The pixels' share of the difference matrix, above 0 to 1 (1: pixels alone).",
)
@click.option(
    "--ranking",
    type=click.Choice(RANKINGS),
    default="distance",
    show_default=True,
    help="voting: cut each image into views (a panorama's 7 crops, a photo's 3 overlapping crops) whose top-k "
    "vote for places; predictions then come in vote order, one per place (vpr.voting). Not with --sequence.",
)
@click.pass_obj
def search(
    api: VPR,
    images,
    k,
    center,
    radius_m,
    cities,
    precision,
    output,
    gateway,
    api_key,
    rerank,
    sequence,
    sequence_length,
    speeds,
    pixels,
    pixel_weight,
    ranking,
):
    """Where were IMAGES taken? Top-k gallery matches for each."""
    sequence_options = _sequence_options(sequence_length, speeds, pixels, pixel_weight) if sequence else False
    if gateway:
        along = {}
        if sequence_options:
            speed_range = (sequence_options.min_speed, sequence_options.max_speed)
            along = {
                "sequence": True,
                "sequence_length": sequence_options.length,
                "speeds": speed_range,
                "pixels": sequence_options.pixels,
                "pixel_weight": sequence_options.pixel_weight,
            }
        rows = _gateway_rows(
            gateway,
            api_key,
            list(images),
            k=k,
            center=_center(center),
            radius_m=radius_m,
            cities=cities,
            precision=precision,
            rerank=rerank,
            ranking=ranking,
            **along,
        )
    else:
        results = api.search(
            list(images),
            k=k,
            center=_center(center),
            radius_m=radius_m,
            cities=cities,
            precision=precision,
            rerank=rerank,
            sequence=sequence_options,
            ranking=ranking,
        )
        rows = [[{**p.to_dict(), "label": p.pano_id or Path(p.image_path).name} for p in preds] for preds in results]
    if output == "json":
        click.echo(
            dump_json(
                [
                    {"query": str(image), "no_match": _no_match(preds), "predictions": preds}
                    for image, preds in zip(images, rows)
                ]
            )
        )
        return
    for image, predictions in zip(images, rows):
        flag = _no_match(predictions)
        note = {
            True: "  NO MATCH: the best distance lies beyond the model's calibrated no-match distance",
            False: "",
            None: "  (confidence uncalibrated for this model: no no-match flag)",
        }[flag]
        click.echo(f"{image}{note}")
        seq = " seq" if sequence else ""  # the sequence score: predictions are in its order
        click.echo(
            f"  {'#':>2} {'city':<8} {'lat':>11} {'lng':>11} {'dist':>7}{seq:>7} {'conf':>4}  {'pano':<14} crop  metro"
        )
        for p in predictions:
            crop = "" if p["crop_index"] is None else p["crop_index"]
            score = f"{p['sequence_score']:>7.3f}" if sequence else ""
            click.echo(
                f"  {p['rank']:>2} {p['city']:<8} {p['lat']:>11.6f} {p['lng']:>11.6f} {p['distance']:>7.4f}{score}"
                f" {p['confidence']:>4}  {p['label']:<14} {crop:>4}  {p['metro']}"
            )


def _sequence_options(length: int, speeds: str, pixels: str, pixel_weight: float) -> SequenceOptions:
    try:
        low, high = (float(part) for part in speeds.split(","))
    except ValueError:
        raise click.BadParameter(f"{speeds!r} is not MIN,MAX (e.g. 0.5,2)", param_hint="--speeds") from None
    return SequenceOptions(length=length, min_speed=low, max_speed=high, pixels=pixels, pixel_weight=pixel_weight)


def _no_match(predictions: list[dict]) -> bool | None:
    """The query's no-match flag, which each of its predictions carries (None: an uncalibrated model, or no
    prediction to carry it)."""
    return predictions[0]["no_match"] if predictions else None


def _gateway_client(url: str, api_key: str | None):
    if not api_key:
        raise click.UsageError("--gateway needs --api-key (or VPR_API_KEY)")
    return Client(url, api_key)


def _gateway_rows(url: str, api_key: str | None, images: list[str], **options) -> list[list[dict]]:
    """The same rows as a local search, answered by a gateway through vpr.sdk."""
    try:
        with _gateway_client(url, api_key) as client:
            results = client.search(images, **options)
    except GatewayError as error:
        raise click.ClickException(str(error)) from None
    return [
        [
            {
                **dataclasses.asdict(p),
                "distance": p.knn_d,
                "crop_index": p.cropped_index,
                "label": p.pano_id or p.item_key,
                "no_match": result.no_match,
            }
            for p in result.predictions
        ]
        for result in results
    ]


@cli.command("eval")
@click.option("--database", type=click.Path(), default=None, help="Database images; built as gallery --city.")
@click.option("--queries", required=True, type=click.Path(), help="Query images with ground truth.")
@click.option("--city", default=None, help="Gallery to search (default 'eval' when --database is given).")
@click.option("--radius-m", default=25.0, show_default=True, help="A prediction this close to the truth is right.")
@click.option(
    "--positives",
    type=click.Path(exists=True),
    default=None,
    help="Explicit ground truth instead of the radius: CSV query_path,positive_path (one row per positive).",
)
@click.option(
    "--rerank/--no-rerank",
    default=False,
    show_default=True,
    help="Re-rank the top candidates by spatial verification of local features.",
)
@click.option(
    "--rerank-k",
    default=20,
    show_default=True,
    type=click.IntRange(1, 100),
    help="Global candidates re-ranked per query.",
)
@click.option(
    "-k",
    "--top-k",
    "k",
    default=20,
    show_default=True,
    type=click.IntRange(1, 100),
    help="Predictions per query (recall is reported up to this N).",
)
@click.option(
    "--out",
    type=click.Path(),
    default=None,
    help="Folder for report.json, report.md, recall.png, failures.png/.html (a path ending in .json: "
    "only the JSON report, there).",
)
@click.option(
    "--gateway",
    envvar="VPR_GATEWAY_URL",
    default=None,
    help="Query through a running cluster's gateway (http://host:port) with cities=[--city]; with "
    "--database, build it through the cluster first (--embedder, --router and its --store).",
)
@click.option("--api-key", envvar="VPR_API_KEY", default=None, help="API key for --gateway (env VPR_API_KEY).")
@click.pass_obj
def evaluate(api: VPR, database, queries, city, radius_m, positives, rerank, rerank_k, k, out, gateway, api_key):
    """Recall@1/5/10/20 of QUERIES against a gallery (built from --database if given)."""
    as_json_file = bool(out) and out.endswith(".json")
    client = _gateway_client(gateway, api_key) if gateway else None
    try:
        report = api.evaluate(
            queries,
            database=database,
            city=city,
            radius_m=radius_m,
            positives=positives,
            k=k,
            rerank=rerank,
            rerank_k=rerank_k,
            out_dir=None if (not out or as_json_file) else out,
            gateway=client,
        )
    except GatewayError as error:
        raise click.ClickException(str(error)) from None
    finally:
        if client is not None:
            client.close()
    if as_json_file:
        Path(out).write_text(dump_json(report))
    recall = "  ".join(f"{key} {v:.3f}" for key, v in report["recall"].items())
    click.echo(f"{report['count']} queries, positives {report['positives']}: {recall}  AP {report['ap']:.3f}")
    timing = ", ".join(f"{key} {v:.1f}" for key, v in report["timing_ms_per_query"].items())
    click.echo(f"re-ranking {'top ' + str(rerank_k) if rerank else 'off'}; ms per query: {timing}")
    click.echo(f"model {report['model_id']}, gallery {', '.join(report['gallery_versions'])}")
    if report["incomplete_queries"]:
        click.echo(
            f"warning: {report['incomplete_queries']} queries lack some city's answer (shards missed their "
            "deadline even after retries); they count as misses",
            err=True,
        )
    if report.get("files"):
        click.echo(f"reports in {out}: " + ", ".join(Path(f).name for f in report["files"].values()))


@cli.command()
@click.option(
    "--data",
    default="var/demo-data",
    show_default=True,
    type=click.Path(),
    help="Where the synthetic panoramas and queries are generated.",
)
@click.option("--panoramas", default=100, show_default=True, help="Panoramas per city.")
@click.option("--queries", default=60, show_default=True, help="Query photos per city.")
@click.option("--serve/--no-serve", default=True, help="After the check, answer searches typed at the prompt.")
@click.pass_obj
def demo(api: VPR, data, panoramas, queries, serve):
    """Build the synthetic demo gallery if missing, print its check, then serve searches."""
    build_demo(api, Path(data), panoramas=panoramas, queries=queries)
    check = check_demo(api, Path(data))
    click.echo(check["summary"])
    if serve:
        serve_prompt(api, Path(data))


@cli.command()
@click.option("--out", required=True, type=click.Path(), help="Run folder: best.pt, metrics.csv/.png, state.pt.")
@click.option("--gallery", type=click.Path(exists=True), help="Training gallery manifest (else synthetic cities).")
@click.option("--queries", type=click.Path(exists=True), help="Training queries manifest, with positions.")
@click.option("--val-gallery", type=click.Path(exists=True), help="Validation gallery manifest.")
@click.option("--val-queries", type=click.Path(exists=True), help="Validation queries manifest.")
@click.option(
    "--synthetic-seeds",
    default=str(FIRST_TRAINING_SEED),
    show_default=True,
    help="Synthetic training cities, comma-separated; several generalise better than one.",
)
@click.option("--val-seed", default=FIRST_TRAINING_SEED + 1, show_default=True, help="Synthetic validation city.")
@click.option(
    "--method",
    type=click.Choice(["triplet", "cosface", "arcface"]),
    default="triplet",
    show_default=True,
    help="Triplets with mined negatives, or CosPlace's classification with a CosFace / ArcFace head.",
)
@click.option("--input-long-side", type=click.IntRange(min=32), default=None, help="Train at this input size.")
@click.option("--train-stages", default=2, show_default=True, help="The backbone's last stages trained.")
@click.option("--epochs", default=5, show_default=True)
@click.option("--queries-per-epoch", type=click.IntRange(min=1), default=None)
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Per step: 4 queries, 32 images.")
@click.option("--lr", type=float, default=None, help="Trained stages: 1e-4 (triplet, Adam), 1e-3 (SGD).")
@click.option("--margin", default=0.1, show_default=True, help="Triplet margin, squared L2.")
@click.option("--dropout", default=0.0, show_default=True)
@click.option("--cache-refresh", default=1000, show_default=True, help="Queries between mining-cache refreshes.")
@click.option(
    "--triplet-weight", default=1.0, show_default=True, help="λm: the untouched triplets (or classified images)."
)
@click.option(
    "--fda-band", default=0.0, show_default=True, help="FDA's L (0 = off): day queries (or images) night-styled."
)
@click.option("--fda-weight", default=1.0, show_default=True, help="λs: the FDA-styled copies' loss.")
@click.option("--revgrad-weight", default=0.0, show_default=True, help="λd: day/night head, gradient reversal.")
@click.option("--augment-copies", default=0, show_default=True, help="Augmented copies per trained image (0 = off).")
@click.option("--brightness", default=Augmentation.brightness, show_default=True, help="Augmentation: jitter ±.")
@click.option("--contrast", default=Augmentation.contrast, show_default=True, help="Augmentation: jitter ±.")
@click.option("--saturation", default=Augmentation.saturation, show_default=True, help="Augmentation: jitter ±.")
@click.option("--perspective", default=Augmentation.perspective, show_default=True, help="Augmentation: corners ±.")
@click.option("--rotation-deg", default=Augmentation.rotation_deg, show_default=True, help="Augmentation: ± degrees.")
@click.option("--cell-m", default=10.0, show_default=True, help="Classification: cell side M, metres.")
@click.option("--heading-bin-deg", default=30.0, show_default=True, help="Classification: heading bin α.")
@click.option("--group-gap", default=5, show_default=True, help="Classification: N cells between a group's.")
@click.option("--heading-gap", default=2, show_default=True, help="Classification: L bins between a group's.")
@click.option("--groups", type=click.IntRange(min=1), default=None, help="The largest groups trained (all).")
@click.option("--min-class-images", default=2, show_default=True, help="Smaller classes are not trained.")
@click.option("--images-per-epoch", type=click.IntRange(min=1), default=None, help="Classification (a group once).")
@click.option("--class-margin", type=float, default=None, help="m: 0.4 (CosFace), 0.5 rad (ArcFace).")
@click.option("--class-scale", default=30.0, show_default=True, help="s of CosFace / ArcFace.")
@click.option("--classifier-lr", default=1e-2, show_default=True, help="The classification heads' SGD rate.")
@click.option("--momentum", default=0.9, show_default=True, help="SGD's (classification).")
@click.option("--seed", default=0, show_default=True)
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True, help="auto: a GPU if any.")
@click.option("--max-steps", type=click.IntRange(min=1), default=None)
@click.pass_obj
def train(api: VPR, out, gallery, queries, val_gallery, val_queries, synthetic_seeds, val_seed, **options):
    """Fine-tune the model (--model/--checkpoint): triplets with hard-negative mining, or CosPlace's
    classification of map cells × heading bins (--method cosface / arcface)."""
    given = [gallery, queries, val_gallery, val_queries]
    if any(given) and not all(given):
        raise click.UsageError("give all of --gallery, --queries, --val-gallery, --val-queries, or none (synthetic)")
    if all(given):
        train_set = TrainingSet.from_manifests(gallery, queries)
        val_set = TrainingSet.from_manifests(val_gallery, val_queries)
    else:
        seeds = _seeds(synthetic_seeds, "--synthetic-seeds")
        if val_seed in seeds:
            raise click.BadParameter(f"{val_seed} is also a training city", param_hint="--val-seed")
        data = Path(out) / "data"
        train_set = training_cities(data, seeds)
        val_set = training_city(data, val_seed, panoramas=30, queries=60)
    augmentation = Augmentation(**{f.name: options.pop(f.name) for f in dataclasses.fields(Augmentation)})
    settings = TrainSettings(
        out_dir=Path(out),
        model=api.descriptor.model_name,
        checkpoint=api.descriptor.checkpoint,
        progress=api.progress,
        augmentation=augmentation,
        **options,
    )
    result = train_model(settings, train_set, val_set)
    click.echo(dump_json({**dataclasses.asdict(result), "checkpoint": str(result.checkpoint)}))


def _seeds(text: str, option: str = "--seeds") -> list[int]:
    try:
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a comma-separated list of seeds", param_hint=option) from None


@cli.command()
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--dim", default=COMPACT_DIM, show_default=True, type=click.IntRange(min=1), help="Descriptor size.")
@click.option(
    "--whiten",
    default=COMPACT_WHITEN,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="The fraction of a whitening: 0 plain PCA, 1 PCA-whitening.",
)
@click.option("--data", default="var/training-data", show_default=True, type=click.Path(), help="Rendered cities.")
@click.option("--seeds", default=",".join(map(str, COMPACT_SEEDS)), show_default=True, help="Training cities.")
@click.option("--panoramas", default=40, show_default=True, type=click.IntRange(min=1), help="Per city.")
@click.option("--queries", default=120, show_default=True, type=click.IntRange(min=1), help="Per city.")
@click.pass_obj
def compact(api: VPR, out, dim, whiten, data, seeds, panoramas, queries):
    """Fit the model's (--model/--checkpoint) compact projection on the synthetic training cities and write it
    as a checkpoint OUT: serve it with VPR_CHECKPOINT=OUT on every tier (its model id says the projection)."""
    spec = api.descriptor
    sides = spec.long_sides
    with tqdm(desc="embedding the training cities", unit="img", disable=not api.progress, leave=False) as bar:
        fitted, provenance = fit_compact(
            spec.load_model(),
            data,
            dim=dim,
            whiten=whiten,
            seeds=_seeds(seeds),
            long_sides=sides,
            progress=bar.update,
            panoramas=panoramas,
            queries=queries,
        )
    save_checkpoint(fitted, out, provenance)
    served = descriptor_model_id(fitted, sides)
    click.echo(dump_json({"checkpoint": out, "model_id": served, "descriptor_dim": dim, **provenance}))


@cli.group("config")
def config_group():
    """The configuration file (--config or VPR_CONFIG) under the environment, as the tiers read it."""


@config_group.command("show")
@click.pass_context
def config_show(ctx):
    """Print the effective configuration of every section, the file under the environment, in TOML, secrets
    masked."""
    click.echo(effective_toml(ctx.find_root().params["config"]), nl=False)


def main(argv=None):
    try:
        cli.main(args=argv, prog_name="vpr", standalone_mode=False)
    except SettingsError as error:
        click.echo(error, err=True)
        sys.exit(2)
    except VPRError as error:
        click.echo(f"error: {error.describe()}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        sys.exit(130)
    except click.ClickException as error:
        error.show()
        sys.exit(error.exit_code)


if __name__ == "__main__":
    main()
