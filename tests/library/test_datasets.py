import json

import pytest

from vpr.datasets import read_images, read_manifest, read_panorama_metadata, read_vpr_folder
from vpr.errors import InputError, NotFoundError


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_manifest_columns_by_header_paths_relative_and_city_option(tmp_path):
    csv_path = write(tmp_path / "sub" / "m.csv", "frame,lng,path,lat,weather\n3,153.028,img/a.jpg,-27.4772,rain\n")
    [record] = read_manifest(csv_path, city="brisbane")
    assert record.path == str((tmp_path / "sub" / "img" / "a.jpg").resolve())
    assert (record.lat, record.lng, record.city) == (-27.4772, 153.028, "brisbane")
    assert record.extra == {"frame": "3", "weather": "rain"}


def test_manifest_city_column_wins_over_option(tmp_path):
    csv_path = write(tmp_path / "m.csv", "path,lat,lng,city,date,heading\na.jpg,45,7,turin,2016-09,90\n")
    [record] = read_manifest(csv_path, city="other")
    assert (record.city, record.date, record.heading) == ("turin", "2016-09", 90.0)


def test_gardens_point_manifest_parses(shared_data):
    records = read_manifest(shared_data / "gardens_point" / "night_right.csv", city="gardens")
    assert len(records) == 200 and records[0].extra["frame"] == "0"
    assert records[0].path.endswith("night_right/Image000.jpg")


@pytest.mark.parametrize(
    "text, match",
    [
        ("path,lat\na.jpg,45\n", r"m.csv:1: field 'lng': missing column\(s\) lng"),
        ("path,lat,lng\na.jpg,95,7\n", r"m.csv:2: field 'lat': 95.0 is out of range"),
        ("path,lat,lng\na.jpg,45,seven\n", r"m.csv:2: field 'lng': 'seven' is not a number"),
        ("path,lat,lng\na.jpg,45,7\nb.jpg,45\n", r"m.csv:3: has 2 values, the header has 3"),
        ("path,lat,lng\n,45,7\n", r"m.csv:2: field 'path': empty path"),
        ("", r"empty CSV"),
    ],
)
def test_bad_manifest_rows_name_file_line_and_field(tmp_path, text, match):
    with pytest.raises(InputError, match=match):
        read_manifest(write(tmp_path / "m.csv", text))


def test_missing_manifest_is_not_found(tmp_path):
    with pytest.raises(NotFoundError, match="no such file"):
        read_images(tmp_path / "nope.csv")


def test_vpr_naming(tmp_path):
    name = "@0543256.96@4178906.92@10@S@37.7549@-122.4194@pano123@@@@@@@.jpg"
    for split in ("database", "queries"):
        write(tmp_path / split / name, "x")
    [record] = read_vpr_folder(tmp_path, "queries")
    assert (record.lat, record.lng, record.pano_id) == (37.7549, -122.4194, "pano123")
    assert read_images(tmp_path, split="database")[0].lat == 37.7549


def test_vpr_naming_bad_names(tmp_path):
    write(tmp_path / "database" / "holiday.jpg", "x")
    with pytest.raises(InputError, match="holiday.jpg: field 'filename'"):
        read_vpr_folder(tmp_path, "database")
    write(tmp_path / "queries" / "@1@2@10@S@123.0@7.0@p@.jpg", "x")
    with pytest.raises(InputError, match="field 'lat'"):
        read_vpr_folder(tmp_path, "queries")
    with pytest.raises(NotFoundError):
        read_vpr_folder(tmp_path, "val")


def test_panorama_metadata_csv_and_json(tmp_path):
    write(tmp_path / "panoramas" / "p1.jpg", "x")
    csv_path = write(tmp_path / "meta.csv", "pano_id,lat,lng,date,city,heading\np1,45.1,7.6,2016-09,turin,30\n")
    [record] = read_panorama_metadata(csv_path)
    assert record.path == str((tmp_path / "panoramas" / "p1.jpg").resolve()) and record.heading == 30.0
    json_path = write(tmp_path / "meta.json", json.dumps([{"pano_id": "p1", "lat": 45.1, "lng": 7.6}]))
    assert read_panorama_metadata(json_path, city="turin")[0].city == "turin"


def test_panorama_metadata_errors(tmp_path):
    with pytest.raises(InputError, match="meta.csv:3: field 'pano_id': pano_id 'p1' repeats line 2"):
        read_panorama_metadata(write(tmp_path / "meta.csv", "pano_id,lat,lng\np1,1,1\np1,2,2\n"))
    with pytest.raises(InputError, match="not valid JSON"):
        read_panorama_metadata(write(tmp_path / "meta.json", "[{"))
    with pytest.raises(InputError, match=r"meta2.json:2: field 'lng'"):
        read_panorama_metadata(
            write(
                tmp_path / "meta2.json",
                json.dumps([{"pano_id": "a", "lat": 1, "lng": 2}, {"pano_id": "b", "lat": 1, "lng": 500}]),
            )
        )
