"""Training descriptor models on geo-tagged images: weakly supervised triplet ranking with NetVLAD-style
hard-negative mining (vpr.training.triplets), or CosPlace's classification of map cells × heading bins with
a CosFace / ArcFace head (vpr.training.classification), both through vpr.training.trainer, on any dataset
the library reads (a gallery manifest and a query manifest with positions) or on synthetic cities rendered
for it (vpr.training.synthetic_data).

    from vpr.training import TrainSettings, train
    result = train(TrainSettings(out_dir="var/train"), train_set, val_set)  # or method="cosface"
    result.checkpoint        # a vpr checkpoint: load_model(checkpoint=...) or VPR_CHECKPOINT serves it
"""

from vpr.training.data import TrainingSet
from vpr.training.loss import triplet_loss
from vpr.training.mining import NegativeMiner
from vpr.training.trainer import TrainResult, TrainSettings, train

__all__ = ["NegativeMiner", "TrainResult", "TrainSettings", "TrainingSet", "train", "triplet_loss"]
