"""The CLI end to end on small galleries, and the clear error each bad input gets."""

import csv
import json

import pytest
from PIL import Image

from tests.support.factories import textured_image
from vpr.cli import main


def run(capsys, *argv):
    """Run `vpr ARGV` in-process; returns (exit code, stdout, stderr)."""
    try:
        main(["--quiet", *argv])
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def manifest(tmp_path):
    rows = []
    for i in range(6):
        path = tmp_path / "imgs" / f"g{i}.jpg"
        path.parent.mkdir(exist_ok=True)
        Image.fromarray(textured_image(100 + i)).save(path)
        rows.append([f"imgs/g{i}.jpg", f"{45.07 + i * 0.001:.6f}", "7.68", "2019-05"])
    path = tmp_path / "gallery.csv"
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows([["path", "lat", "lng", "date"], *rows])
    return path


@pytest.fixture
def built(tmp_path, manifest, capsys):
    store = tmp_path / "store"
    code, out, err = run(capsys, "--store", str(store), "gallery", "build", "turin", str(manifest))
    assert code == 0, err
    return store


def test_build_info_search_json_and_table(built, tmp_path, capsys):
    report = None
    code, out, _ = run(capsys, "--store", str(built), "gallery", "info", "turin")
    assert code == 0
    [info] = json.loads(out)
    assert info["count"] == 6 and info["version"] == "v000001" and info["model_id"].startswith("lite0-gem-320")
    query = tmp_path / "imgs" / "g2.jpg"
    code, out, _ = run(capsys, "--store", str(built), "search", str(query), "-k", "3", "--format", "json")
    [result] = json.loads(out)
    top = result["predictions"][0]
    assert top["lat"] == pytest.approx(45.072) and top["rank"] == 1 and top["gallery_version"] == "v000001"
    code, out, _ = run(
        capsys, "--store", str(built), "search", str(query), "--center", "45.075,7.68", "--radius-m", "150"
    )
    assert code == 0 and "turin" in out
    lats = [float(line.split()[2]) for line in out.splitlines()[2:]]
    assert lats and all(abs(lat - 45.075) <= 0.0014 for lat in lats), report


def test_search_ranking_voting_votes_the_views_of_each_image(built, tmp_path, capsys):
    query = tmp_path / "imgs" / "g2.jpg"
    code, out, err = run(
        capsys, "--store", str(built), "search", str(query), "-k", "3", "--ranking", "voting", "--format", "json"
    )
    assert code == 0, err
    [result] = json.loads(out)
    predictions = result["predictions"]
    assert predictions[0]["lat"] == pytest.approx(45.072)  # its three crops find the image they were cut from
    assert predictions[0]["distance"] > 1e-4  # reported by a crop's hit: the whole image would lie at 0
    assert len({(p["lat"], p["lng"]) for p in predictions}) == 3  # one prediction per place
    code, _, err = run(capsys, "--store", str(built), "search", str(query), "--ranking", "foo")
    assert code == 2 and "--ranking" in err
    code, _, err = run(
        capsys, "--store", str(built), "search", str(query), str(query), "--sequence", "--ranking", "voting"
    )
    assert code == 2 and "ranking" in err


def test_update_remove_rollback(built, tmp_path, capsys):
    extra = tmp_path / "extra.csv"
    Image.fromarray(textured_image(999)).save(tmp_path / "imgs" / "new.jpg")
    extra.write_text("path,lat,lng\nimgs/new.jpg,45.1,7.7\n")
    code, out, _ = run(capsys, "--store", str(built), "gallery", "update", "turin", str(extra))
    assert json.loads(out)["embedded"] == 1 and json.loads(out)["count"] == 7
    key = str((tmp_path / "imgs" / "new.jpg").resolve())
    code, out, _ = run(capsys, "--store", str(built), "gallery", "remove", "turin", key)
    assert json.loads(out)["count"] == 6
    code, out, _ = run(capsys, "--store", str(built), "gallery", "rollback", "turin", "v000002")
    assert code == 0 and "v000002" in out


def test_error_unreadable_image(built, tmp_path, capsys):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8 not really")
    code, _, err = run(capsys, "--store", str(built), "search", str(bad))
    assert code == 2 and "bad.jpg: not a readable image" in err


def test_error_missing_csv_column(tmp_path, capsys):
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,latitude\na.jpg,45\n")
    code, _, err = run(capsys, "--store", str(tmp_path / "s"), "gallery", "build", "turin", str(manifest))
    assert code == 2 and "m.csv:1: field 'lng': missing column(s) lng" in err


def test_error_coordinates_out_of_range(tmp_path, manifest, capsys):
    manifest.write_text(manifest.read_text().replace("7.68", "187.68", 1))
    code, _, err = run(capsys, "--store", str(tmp_path / "s"), "gallery", "build", "turin", str(manifest))
    assert code == 2 and "gallery.csv:2: field 'lng': 187.68 is out of range [-180, 180]" in err
    code, _, err = run(
        capsys, "--store", str(tmp_path / "s"), "search", str(manifest), "--center", "95,7", "--radius-m", "10"
    )
    assert code == 2 and "field 'lat'" in err


def test_error_model_mismatch(built, tmp_path, capsys):
    code, _, err = run(
        capsys, "--store", str(built), "--model", "lite0-cmap", "search", str(tmp_path / "imgs" / "g0.jpg")
    )
    assert code == 2 and "field 'model_id'" in err and "was built with lite0-gem" in err


def test_an_update_under_another_model_is_refused_naming_both_ids_until_rebuild(built, tmp_path, capsys):
    extra = tmp_path / "extra.csv"
    Image.fromarray(textured_image(998)).save(tmp_path / "imgs" / "other.jpg")
    extra.write_text("path,lat,lng\nimgs/other.jpg,45.1,7.7\n")
    old_model = json.loads(run(capsys, "--store", str(built), "gallery", "info", "turin")[1])[0]["model_id"]
    other = ("--store", str(built), "--model", "lite0-cmap", "gallery", "update", "turin", str(extra))
    code, _, err = run(capsys, *other)
    assert code == 2 and "field 'model_id'" in err and old_model in err and "lite0-cmap" in err and "--rebuild" in err
    assert json.loads(run(capsys, "--store", str(built), "gallery", "info", "turin")[1])[0]["version"] == "v000001"
    code, out, err = run(capsys, *other, "--rebuild")
    assert code == 0, err
    assert json.loads(out)["embedded"] == json.loads(out)["count"] == 7  # the 6 items and the new one
    [info] = json.loads(run(capsys, "--store", str(built), "gallery", "info", "turin")[1])
    assert info["model_id"].startswith("lite0-cmap") and info["version"] == "v000002"
    code, out, err = run(capsys, "--store", str(built), "--model", "lite0-cmap", "gallery", "update", "turin",
                         str(extra), "--rebuild")  # fmt: skip
    assert code == 0 and json.loads(out)["embedded"] == 7  # the same model: every item embedded again


def test_error_corrupt_index(built, tmp_path, capsys):
    """A flat gallery searches its descriptor segments: a damaged one is named, and the CLI exits 2."""
    manifest = json.loads((built / "turin" / "versions" / "v000001" / "manifest.json").read_text())
    segment = built / "turin" / "segments" / manifest["segments"][0]["descriptors"]["file"]
    segment.write_bytes(b"garbage")
    code, _, err = run(capsys, "--store", str(built), "search", str(tmp_path / "imgs" / "g0.jpg"))
    assert code == 2 and f"{segment.name}: segment holds 7 bytes" in err


def test_bad_long_sides_name_the_option(built, tmp_path, capsys):
    code, _, err = run(
        capsys, "--store", str(built), "--long-sides", "320,x", "search", str(tmp_path / "imgs" / "g0.jpg")
    )
    assert code == 2 and "--long-sides" in err and "'320,x'" in err


def test_error_unknown_model_and_city(built, tmp_path, capsys):
    code, _, err = run(capsys, "--store", str(built), "--model", "nope", "search", str(tmp_path / "imgs" / "g0.jpg"))
    assert code == 2 and "nope" in err and "lite0-gem" in err
    code, _, err = run(capsys, "--store", str(built), "search", "--city", "rome", str(tmp_path / "imgs" / "g0.jpg"))
    assert code == 2 and "unknown city 'rome'" in err


def test_the_configuration_file_sets_the_store_and_the_descriptor_under_the_environment(
    built, tmp_path, capsys, monkeypatch
):
    """`--config`: [cli] and [descriptor] are the options' defaults; the environment and the options win."""
    for name in ("VPR_CONFIG", "VPR_STORE", "VPR_LONG_SIDES", "VPR_MODEL"):
        monkeypatch.delenv(name, raising=False)
    config = tmp_path / "vpr.toml"
    config.write_text(f'[cli]\nstore = "{built}"\n[descriptor]\nmodel_name = "lite0-cmap"\n')
    query = str(tmp_path / "imgs" / "g0.jpg")
    code, out, _ = run(capsys, "--config", str(config), "gallery", "info", "turin")
    assert code == 0 and json.loads(out)[0]["count"] == 6  # the file's store
    code, _, err = run(capsys, "--config", str(config), "search", query)
    assert code == 2 and "was built with lite0-gem" in err  # the file's model
    monkeypatch.setenv("VPR_MODEL", "lite0-gem")
    code, out, err = run(capsys, "--config", str(config), "search", query, "--format", "json")
    assert code == 0, err
    monkeypatch.delenv("VPR_MODEL")
    code, _, err = run(capsys, "--config", str(config), "--model", "lite0-gem", "search", query)
    assert code == 0, err
    config.write_text(f'[cli]\nstore = "{built}"\nstor = "x"\n')
    code, _, err = run(capsys, "--config", str(config), "gallery", "info")
    assert code == 2 and f"{config}: [cli] stor: unknown key" in err


def test_build_split_into_partitions_searches_as_a_whole(tmp_path, manifest, capsys):
    # panorama ids, not paths under tmp_path, name the places: their partitions are the same on every run
    rows = list(csv.reader(manifest.open()))
    with manifest.open("w", newline="") as handle:
        csv.writer(handle).writerows(
            [[*rows[0], "pano_id", "crop_index"], *([*row, f"p{i}", "0"] for i, row in enumerate(rows[1:]))]
        )
    store = str(tmp_path / "split")
    code, _, err = run(capsys, "--store", store, "gallery", "build", "turin", str(manifest), "--partitions", "2")
    assert code == 0, err
    code, out, _ = run(capsys, "--store", store, "gallery", "info", "turin")
    [info] = json.loads(out)
    assert [part["count"] for part in info["partitions"]] and sum(p["count"] for p in info["partitions"]) == 6
    query = tmp_path / "imgs" / "g4.jpg"
    code, out, _ = run(capsys, "--store", store, "search", str(query), "-k", "6", "--format", "json")
    [result] = json.loads(out)
    assert code == 0 and len(result["predictions"]) == 6  # every partition searched and merged
    assert result["predictions"][0]["lat"] == pytest.approx(45.074)
    code, out, err = run(capsys, "--store", store, "gallery", "split", "turin", "1")
    assert code == 0 and json.loads(out) == {"city": "turin", "version": "v000002", "partitions": None}, err
    code, out, _ = run(capsys, "--store", store, "search", str(query), "-k", "6", "--format", "json")
    assert [p["item_key"] for p in json.loads(out)[0]["predictions"]] == [p["item_key"] for p in result["predictions"]]
    code, _, err = run(capsys, "--store", store, "gallery", "build", "turin", str(manifest), "--partitions", "0")
    assert code == 2 and "--partitions" in err


def test_train_names_a_validation_city_that_is_also_a_training_city(tmp_path, capsys):
    code, _, err = run(capsys, "train", "--out", str(tmp_path / "run"), "--synthetic-seeds", "1000,1001")
    assert code == 2 and "--val-seed" in err and "1001 is also a training city" in err
    code, _, err = run(capsys, "train", "--out", str(tmp_path / "run"), "--synthetic-seeds", "1000,x")
    assert code == 2 and "--synthetic-seeds" in err and "'1000,x'" in err
    assert not (tmp_path / "run").exists()  # refused before anything was rendered
