"""A checkpoint of `vpr train` served by the embedder service by its path alone: ONNX Runtime passes its
agreement probe on the trained weights, the service's descriptors are the trainer's, and a gallery of the
pretrained model is updated with it only when rebuilt, then searched."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.factories import tiny_training_sets
from vpr.cluster.remote import RemoteEmbedder
from vpr.embedding import Embedder
from vpr.errors import ModelMismatchError
from vpr.forward import OnnxForward
from vpr.gallery.store import GalleryStore
from vpr.models import load_model
from vpr.training import TrainSettings, train
from vpr.training.trainer import CachedTrunk, Trainable

SIDE = 64


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("trained")
    train_set, val_set = tiny_training_sets(folder)
    settings = TrainSettings(
        out_dir=folder / "run",
        input_long_side=SIDE,
        epochs=1,
        queries_per_epoch=6,
        batch_size=2,
        lr=1e-2,
        negatives_pool=50,
        cache_refresh=4,
        max_steps=3,
        progress=False,
        dropout=0.1,
    )  # fmt: skip  (dropout is in the model's config: a new model id whichever epoch validation keeps)
    return train(settings, train_set, val_set), val_set


def test_the_service_serves_a_trained_checkpoint_as_the_trainer_describes_it(start_embedder, trained, tmp_path):
    result, val_set = trained
    embedder = start_embedder(engine="onnxruntime", checkpoint=result.checkpoint, input_long_side=None)
    assert isinstance(embedder.servicer.backend, OnnxForward)  # it serves only once its probe passed
    model = load_model(checkpoint=result.checkpoint)
    assert model.model_id == result.model_id != load_model(input_long_side=SIDE).model_id
    paths = [record.path for record in val_set.queries[:4]]
    stages = model.backbone.stages()
    trainer_view = Trainable(model, stages[-2:], CachedTrunk(model, stages[:-2], paths, progress=False))
    with RemoteEmbedder(f"127.0.0.1:{embedder.port}") as remote:
        assert remote.model_id == result.model_id
        served = remote.embed_files(paths)
        assert (trainer_view.descriptors(paths) * served).sum(axis=1).min() >= 0.999

        store = GalleryStore(tmp_path / "store")
        gallery = list(val_set.gallery)
        store.build("florence", gallery, Embedder(load_model(input_long_side=SIDE)))
        pretrained_id = store.manifest("florence")["model_id"]
        with pytest.raises(ModelMismatchError, match=f"{pretrained_id}.*{result.model_id}.*--rebuild"):
            store.build("florence", gallery[:1], remote, add_to_current=True)
        report = store.build("florence", gallery[:1], remote, add_to_current=True, rebuild=True)
        assert report.embedded == len(gallery) and store.manifest("florence")["model_id"] == result.model_id

        version = store.open("florence")
        [hits] = version.search(remote.embed_files([gallery[5].path]), 1, result.model_id)
        assert version.items.item(hits[0][1])["pano_id"] == gallery[5].pano_id
        assert np.isclose(hits[0][0], 0, atol=1e-4)
