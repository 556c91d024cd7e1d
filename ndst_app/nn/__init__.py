"""Networks of NDST: the Baseline Driving Model, the Personalized Block, and their training.

Only torch, numpy, cv2 and ndst_app.types/config are imported here; the simulator and the app
depend on this package, never the other way round.
"""

from ndst_app.nn.bdm import BDM
from ndst_app.nn.checkpoint import (
    CARD_NAME,
    WEIGHTS_NAME,
    ModelError,
    file_sha256,
    load_bdm,
    load_pb,
    read_card,
    save_model,
)
from ndst_app.nn.pb import NDST, PB
from ndst_app.nn.preprocess import ActionScale, InputConfig, crop_resize, to_tensor
from ndst_app.nn.train import (
    Progress,
    TrainConfig,
    chunk_split,
    compute_features,
    random_split,
    refit_pb_head,
    train_bdm,
    train_pb,
)

__all__ = [
    "BDM",
    "CARD_NAME",
    "NDST",
    "PB",
    "WEIGHTS_NAME",
    "ActionScale",
    "InputConfig",
    "ModelError",
    "Progress",
    "TrainConfig",
    "chunk_split",
    "compute_features",
    "crop_resize",
    "file_sha256",
    "load_bdm",
    "load_pb",
    "random_split",
    "refit_pb_head",
    "read_card",
    "save_model",
    "to_tensor",
    "train_bdm",
    "train_pb",
]
