"""The compact descriptor: a PCA(-whitening) projection fitted on synthetic training cities, kept in a checkpoint that
serves as any other (its model id and size say the projection), and `vpr compact` that writes it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from tests.library.test_cli import run
from tests.support.factories import textured_image, tiny_training_sets
from vpr.embedding import Embedder
from vpr.images import decode_image
from vpr.models import load_model
from vpr.models.checkpoints import read_checkpoint, save_checkpoint
from vpr.multiscale import DEFAULT_LONG_SIDES, combine_scales
from vpr.training import TrainSettings, train
from vpr.training.compact import fit_compact, unprojected

TINY = {"seeds": (1000,), "panoramas": 3, "queries": 6}  # 21 crops + 6 queries, two scales: 54 rows


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    base = load_model()
    model, provenance = fit_compact(base, tmp_path_factory.mktemp("cities"), dim=16, **TINY)
    return base, model, provenance


def test_the_projection_is_part_of_the_model_and_its_id(fitted):
    base, model, provenance = fitted
    assert model.descriptor_dim == 16 and base.descriptor_dim == 1280
    assert model.model_id != base.model_id and "-d16-" in model.model_id
    assert provenance["projection"] == {"dim": 16, "whiten": 0.25, "fitted_on": "synthetic train-1000", "images": 27}
    assert provenance["base_model_id"] == base.model_id and provenance["seeds"] == [1000]


def test_the_served_descriptor_is_the_projection_of_each_scale_combined(fitted, tmp_path):
    """What bench/bench_projection.py applies to cached rows is what the served model computes."""
    base, model, _ = fitted
    path = tmp_path / "photo.jpg"
    Image.fromarray(textured_image(7)).save(path)
    rows = unprojected(base, decode_image(str(path)).pixels)
    weight, bias = model.projection.weight.detach().numpy(), model.projection.bias.detach().numpy()
    projected = rows @ weight.T + bias
    projected /= np.linalg.norm(projected, axis=1, keepdims=True)
    expected = combine_scales(projected[None])[0]
    served = Embedder(model, DEFAULT_LONG_SIDES).embed_files([str(path)])[0]
    assert float(served @ expected) > 0.9999


def test_vpr_compact_writes_a_checkpoint_that_serves(tmp_path, capsys):
    out = tmp_path / "compact.pt"
    options = ["--seeds", "1000", "--panoramas", "3", "--queries", "6", "--data", str(tmp_path / "cities")]
    code, stdout, err = run(capsys, "compact", str(out), "--dim", "24", "--whiten", "0", *options)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["descriptor_dim"] == 24 and report["projection"]["whiten"] == 0
    assert report["model_id"].endswith("-ms320+512") and "-d24-" in report["model_id"]
    provenance = read_checkpoint(out).extra["provenance"]
    assert provenance["projection"]["dim"] == 24 and "commit" in provenance
    served = load_model(checkpoint=out)
    assert served.descriptor_dim == 24 and report["model_id"].startswith(served.model_id)
    code, _, err = run(capsys, "compact", str(out), "--seeds", "12,x")
    assert code == 2 and "--seeds" in err
    code, _, err = run(capsys, "compact", str(out), "--whiten", "1.5")
    assert code == 2 and "--whiten" in err


def test_training_a_compact_model_refits_its_projection(fitted, tmp_path, tmp_path_factory):
    """The projection is frozen while the trunk's last stages train; after the run it is fitted again for the
    trained weights, so best.pt's id says the new projection."""
    _, model, _ = fitted
    start = tmp_path / "compact.pt"
    save_checkpoint(model, start)
    folder = tmp_path_factory.mktemp("training-cities")
    train_set, val_set = tiny_training_sets(folder, panoramas=4, queries=12)
    settings = TrainSettings(
        out_dir=tmp_path / "run", checkpoint=start, input_long_side=160, epochs=1, queries_per_epoch=4,
        batch_size=2, negatives_pool=20, max_steps=2, progress=False, projection_long_sides=(160,),
    )  # fmt: skip
    result = train(settings, train_set, val_set)
    trained = load_model(checkpoint=result.checkpoint)
    assert trained.descriptor_dim == 16 and trained.config.whiten == 0.25
    assert not torch.equal(trained.projection.weight, model.projection.weight)
    refit = read_checkpoint(result.checkpoint).extra["provenance"]["projection_refitted"]
    assert refit == {"on": train_set.name, "images": 40, "long_sides": [160]}
    assert result.model_id == trained.model_id
