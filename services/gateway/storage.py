"""Saved predictions: the query image and its top-N gallery images under predictions/<uid>_<timestamp>/.

    <storage_dir>/predictions/3_2021-02-02_11-04-17/q0.jpg           query 0 as uploaded
    <storage_dir>/predictions/3_2021-02-02_11-04-17/q0_p1.jpg        its rank-1 gallery image

Names are built from indices only, so they cannot collide whatever a client calls its files: a query is
`q<index><suffix>` (no underscore), a prediction `q<index>_p<rank><suffix>`, and the two shapes share no name.
The uploaded name is kept as metadata (the answer's `query.name`, the history's `files`), never in a path;
only its image suffix is reused. Files are created exclusively: a name that exists already is a bug, refused
loudly rather than written over.

URLs are the thesis's relative form, `predictions/<folder>/<file>`, served by GET /predictions/... to
the owner (the uid in the folder name) and admins only. The timestamp in the name (the app's clock)
is also what the retention sweep reads, so a clock moved in a test ages entries as real time would.
"""

from __future__ import annotations

import logging
import re
import shutil
from datetime import datetime, timedelta
from pathlib import Path

from services.gateway.errors import ApiError

log = logging.getLogger(__name__)

TIME_FORMAT = "%Y-%m-%d_%H-%M-%S"
FOLDER = re.compile(r"^(\d+)_(\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2})(?:-\d+)?$")
FILE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".gif", ".tif", ".tiff")


def _suffix(name: str) -> str:
    """The name's image suffix (lower case), else .jpg: the only part of a client's name that reaches a path."""
    suffix = Path(name or "").suffix.lower()
    return suffix if suffix in IMAGE_SUFFIXES else ".jpg"


def query_file(index: int, uploaded_name: str) -> str:
    return f"q{index}{_suffix(uploaded_name)}"


def prediction_file(index: int, rank: int, gallery_path: str) -> str:
    return f"q{index}_p{rank}{_suffix(gallery_path)}"


class PredictionStore:
    def __init__(self, root: Path, clock):
        self.root = Path(root)
        self.clock = clock

    def new_folder(self, user_id: int) -> str:
        self.root.mkdir(parents=True, exist_ok=True)
        stamp = f"{user_id}_{self.clock():{TIME_FORMAT}}"
        for attempt in range(1, 1000):
            name = stamp if attempt == 1 else f"{stamp}-{attempt}"  # two searches within one second
            try:
                (self.root / name).mkdir()
                return name
            except FileExistsError:
                continue
        raise ApiError(503, "cannot allocate a folder for saved predictions")

    def url(self, folder: str, name: str) -> str:
        return f"predictions/{folder}/{name}"

    def save_query(self, folder: str, index: int, filename: str, data: bytes) -> str:
        name = query_file(index, filename)
        with open(self.root / folder / name, "xb") as target:
            target.write(data)
        return self.url(folder, name)

    def save_prediction(self, folder: str, index: int, rank: int, source: str) -> str | None:
        """Copy a gallery image; None when the gallery file is not reachable from this host."""
        name = prediction_file(index, rank, source)
        try:
            with open(source, "rb") as gallery_file:
                with open(self.root / folder / name, "xb") as target:
                    shutil.copyfileobj(gallery_file, target)
        except FileExistsError:  # an OSError too, but a bug here, not a missing gallery file
            raise
        except OSError as error:
            log.warning("cannot save gallery image %s: %s", source, error.strerror)
            return None
        return self.url(folder, name)

    def resolve(self, folder: str, name: str, user_id: int, is_admin: bool) -> Path:
        """The file, for its owner or an admin; 404 otherwise (a stranger learns nothing of its existence)."""
        match = FOLDER.fullmatch(folder)
        missing = ApiError(404, "no such saved prediction", field="path")
        if not match or not FILE.fullmatch(name):
            raise missing
        if not is_admin and int(match.group(1)) != user_id:
            raise missing
        path = self.root / folder / name
        if not path.is_file():
            raise missing
        return path

    def purge(self, retention: timedelta) -> list[str]:
        """Delete folders older than `retention`; returns their names."""
        if not self.root.is_dir():
            return []
        cutoff = self.clock() - retention
        removed = []
        for folder in self.root.iterdir():
            match = FOLDER.fullmatch(folder.name)
            if not match or not folder.is_dir():
                continue
            if datetime.strptime(match.group(2), TIME_FORMAT) < cutoff:
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder.name)
        if removed:
            log.info("retention: deleted %d saved prediction folder(s) older than %s", len(removed), retention)
        return sorted(removed)
