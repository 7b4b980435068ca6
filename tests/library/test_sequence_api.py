"""Sequence search through the Python API and the CLI, with the real model on a small street.

The street is one long strip of textures; the gallery is 40 windows along it, 32 px apart, listed in a
shuffled manifest whose `frame` column gives the order back. A drive's frames are windows 14 px past the
gallery's and at dusk (0.3 of the brightness): a single frame often takes the neighbour, the sequence does not.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from tests.library.test_cli import run
from tests.support.factories import textured_image
from vpr.api import VPR
from vpr.errors import InputError
from vpr.sequence import SequenceOptions

PLACES = 40
STEP = 32  # px between gallery windows
OFFSET = 14  # px a frame lies past its place's window
DUSK = 0.3  # brightness of the drive against the gallery


def street() -> np.ndarray:
    return np.concatenate([textured_image(500 + i, 96, 128) for i in range(12)], axis=1)


def window(strip: np.ndarray, x: int, brightness: float = 1.0) -> np.ndarray:
    return np.clip(strip[:, x : x + 128].astype(np.float32) * brightness, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def drive(tmp_path_factory, model):
    """(api, city, frames(speed) -> (pixels, true places)) over a built gallery."""
    from vpr.embedding import Embedder

    root = tmp_path_factory.mktemp("drive")
    strip = street()
    order = np.random.default_rng(4).permutation(PLACES)  # the build order is not the street's
    rows = []
    for place in order:
        path = root / "gallery" / f"w{place:02d}.jpg"
        path.parent.mkdir(exist_ok=True)
        Image.fromarray(window(strip, place * STEP)).save(path, quality=95)
        rows.append([f"gallery/{path.name}", f"{45.0 + place * 2e-4:.6f}", "7.6", str(place)])
    manifest = root / "gallery.csv"
    with manifest.open("w", newline="") as handle:
        csv.writer(handle).writerows([["path", "lat", "lng", "frame"], *rows])
    api = VPR(root / "store", progress=False, embedder=Embedder(model))
    api.build("street", manifest)

    def frames(speed: float, count: int):
        truth = np.floor(np.arange(count) * speed + 0.5).astype(int)
        return [window(strip, t * STEP + OFFSET, DUSK) for t in truth], truth

    return api, "street", frames, manifest


def places_of(predictions) -> list[int]:
    return [int(p.image_path[-6:-4]) for p in predictions]


def right(predicted: int, truth: int) -> bool:
    # A frame 14 px past window `truth` shows parts of windows truth and truth + 1.
    return predicted in (truth, truth + 1)


@pytest.mark.parametrize("speed, count", [(1.0, 38), (2.0, 19)])
def test_the_sequence_finds_the_drive_where_single_frames_miss(drive, speed, count):
    api, city, frames, _ = drive
    pixels, truth = frames(speed, count)
    single = api.search(pixels, k=1, cities=[city])
    sequence = api.search(pixels, k=3, cities=[city], sequence=SequenceOptions(length=8))
    full = slice(7, None)  # frames with a whole window behind them
    single_r1 = np.mean([right(places_of(p)[0], t) for p, t in zip(single[full], truth[full])])
    sequence_r1 = np.mean([right(places_of(p)[0], t) for p, t in zip(sequence[full], truth[full])])
    assert sequence_r1 >= 0.9 and sequence_r1 >= single_r1 + 0.1, (single_r1, sequence_r1)
    for predictions in sequence:
        assert [p.rank for p in predictions] == [1, 2, 3]
        scores = [p.sequence_score for p in predictions]
        assert None not in scores and scores == sorted(scores, reverse=True)
        assert sum(p.confidence for p in predictions) <= 101


def test_sequence_options_and_combinations_are_checked(drive):
    api, city, frames, _ = drive
    pixels, _ = frames(1.0, 4)
    with pytest.raises(InputError) as caught:
        api.search(pixels, cities=[city], sequence=True, ranking="voting")
    assert caught.value.field == "ranking"
    with pytest.raises(InputError) as caught:
        api.search(pixels, cities=[city], sequence="yes")
    assert caught.value.field == "sequence"
    with pytest.raises(InputError) as caught:
        api.search([], cities=[city], sequence=True)
    assert caught.value.field == "frames"


def test_a_re_ranked_sequence_verifies_each_frame_and_still_follows_the_drive(drive):
    api, city, frames, _ = drive
    pixels, truth = frames(1.0, 20)
    sequence = SequenceOptions(length=8)
    plain = api.search(pixels, k=3, cities=[city], sequence=sequence)
    reranked = api.search(pixels, k=3, cities=[city], sequence=sequence, rerank=True, rerank_k=10)
    full = slice(7, None)
    assert np.mean([right(places_of(p)[0], t) for p, t in zip(reranked[full], truth[full])]) >= 0.9
    for predictions in reranked:
        scores = [p.sequence_score for p in predictions]
        assert None not in scores and scores == sorted(scores, reverse=True)
    # The verification entered the lines: the scores moved, and the candidates' features were extracted.
    assert any(abs(a.sequence_score - b.sequence_score) > 1e-3 for p, q in zip(plain, reranked) for a, b in zip(p, q))
    assert list((api.store.root / city / "local-features").rglob("*.npz"))


def test_cli_search_sequence_json_and_table(drive, tmp_path, capsys):
    _, _, frames, manifest = drive
    pixels, truth = frames(1.0, 12)
    paths = []
    for i, image in enumerate(pixels):
        paths.append(str(tmp_path / f"f{i:02d}.jpg"))
        Image.fromarray(image).save(paths[-1], quality=95)
    # The CLI's own model (320 px, one scale), so its own gallery.
    store = str(tmp_path / "store")
    code, _, err = run(capsys, "--store", store, "--long-sides", "", "gallery", "build", "street", str(manifest))
    assert code == 0, err
    code, out, err = run(
        capsys, "--store", store, "--long-sides", "", "search", *paths, "-k", "2", "--sequence",
        "--sequence-length", "6", "--speeds", "0.5,2", "--format", "json",
    )  # fmt: skip
    assert code == 0, err
    results = json.loads(out)
    assert [r["query"] for r in results] == paths
    assert all(len(r["predictions"]) == 2 and r["predictions"][0]["sequence_score"] is not None for r in results)
    last = results[-1]["predictions"][0]
    assert right(int(last["image_path"][-6:-4]), truth[-1])
    code, out, _ = run(capsys, "--store", store, "--long-sides", "", "search", *paths[:3], "--sequence")
    assert code == 0 and " seq " in out.splitlines()[1]
    code, _, err = run(capsys, "--store", store, "search", *paths[:3], "--sequence", "--speeds", "2,0.5")
    assert code == 2 and "min_speed" in err
    code, _, err = run(capsys, "--store", store, "search", *paths[:3], "--sequence", "--speeds", "fast")
    assert code == 2 and "--speeds" in err
    # The windows are 128 px wide, tiny by the rule: the gallery holds thumbnails, so "on" is served.
    for mode in ("on", "off"):
        code, _, err = run(
            capsys, "--store", store, "--long-sides", "", "search", *paths[:3], "--sequence", "--pixels", mode
        )
        assert code == 0, err
    code, _, err = run(capsys, "--store", store, "search", *paths[:3], "--sequence", "--pixels", "maybe")
    assert code == 2 and "--pixels" in err
    code, _, err = run(
        capsys, "--store", store, "--long-sides", "", "search", *paths[:3], "--sequence", "--pixel-weight", "1"
    )
    assert code == 0, err
    code, _, err = run(capsys, "--store", store, "search", *paths[:3], "--sequence", "--pixel-weight", "0")
    assert code != 0 and "pixel_weight" in err
