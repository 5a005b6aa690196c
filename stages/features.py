"""Stage ``features``: a pretrained base's frozen image features of every frame of a dataset.

Fine-tuning with a frozen vision encoder (``train.encoder = "frozen"``) never needs the CNN's
backward pass, and its forward pass gives the same numbers every epoch, so it is computed once
here and cached: the stage is keyed by the base and the dataset. The policy that fine-tuning
saves still holds the base's encoder, so evaluation computes the same features from the
images (:meth:`stages.policy.model.PolicyNet.image_features`).

Augmentation is cached too: besides each frame's own features, ``copies`` versions of the frame
shifted by up to ``scene_shift`` px (the scene camera) and ``wrist_shift`` px (the wrist
camera, where a pixel is millimetres at the approach: a small shift keeps its offsets
meaningful), with replicated borders; training draws one of the 1 + copies per sample.

    features.h5   /<demo>/<camera obs key>  float32 (T, 1 + copies, D): copy 0 unshifted
                  attrs: encoder_digest (sha256 of the encoder weights), image_size, copies,
                  base (the base's key), dataset (the dataset file's name)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from stages.common.errors import BadInput
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import check, setting
from stages.common.stage import Stage

WRIST_KEY = "robot0_eye_in_hand_image"


@dataclass(frozen=True)
class FeaturesConfig:
    """copies: shifted versions per frame besides the frame itself; scene_shift, wrist_shift:
    their largest shift [px at the dataset's image size]; seed: of the shifts."""

    copies: int = setting(4, "Shifted versions per frame besides the frame itself.", low=0)
    scene_shift: int = setting(4, "Largest shift of the scene camera's frames.", low=0,
                               unit="px")
    wrist_shift: int = setting(1, "Largest shift of the wrist camera's frames.", low=0,
                               unit="px")
    seed: int = setting(0, "Seed of the shifts.", low=0)

    def __post_init__(self) -> None:
        check(self, "features")

    def shift(self, camera: str) -> int:
        return self.wrist_shift if camera == WRIST_KEY else self.scene_shift


def run(config: FeaturesConfig, inputs: dict, out_dir: Path,
        progress: ProgressFn | None = None, batch: int = 256, threads: int | None = None) -> Path:
    """Encode every frame of ``inputs["dataset"]`` with ``inputs["base"]``'s image encoders.

    Runtime (not in the key): ``batch`` frames encoded at once, ``threads`` torch threads."""
    import h5py
    import torch

    from stages.common.files import write_bytes_atomic
    from stages.data import schema
    from stages.data.files import memory_name
    from stages.data.validate import validate_dataset
    from stages.policy.checkpoint import load_model
    from stages.policy.dataset import random_shift
    from stages.policy.encoders import FEATURES_FILE, encoder_digest
    from stages.policy.trainer import TorchSettings
    from stages.train import dataset_path

    progress = progress or no_progress
    for name in ("dataset", "base"):
        if name not in inputs:
            raise BadInput(f"features needs inputs 'dataset' and 'base'; got {sorted(inputs)}")
    info = validate_dataset(dataset_path(inputs))
    net, _, base_config = load_model(Path(inputs["base"]))
    missing = [k for k in net.cfg.cameras if k not in info.cameras]
    if missing:
        raise BadInput(f"{inputs['base']}: the base encodes cameras {missing} the dataset lacks")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / FEATURES_FILE
    generator = torch.Generator().manual_seed(config.seed)
    progress(0, len(info.demos), "demos")
    # built in memory and written with plain I/O (stages.data.files): a full disk is one error
    with TorchSettings(threads), torch.no_grad(), h5py.File(info.path, "r") as src, \
            h5py.File(memory_name(final), "w", driver="core", backing_store=False) as dst:
        dst.attrs.update(encoder_digest=encoder_digest(net), image_size=info.image_size,
                         copies=config.copies, dataset=info.path.name,
                         base=json.dumps(base_config.get("train", {}), sort_keys=True))
        for i, demo in enumerate(info.demos):
            group = dst.create_group(demo)
            for camera in net.cfg.cameras:
                frames = torch.from_numpy(src[f"{schema.DATA}/{demo}/{schema.OBS}/{camera}"][()])
                out = []
                for start in range(0, len(frames), batch):
                    chunk = frames[start : start + batch]  # (b, S, S, 3) uint8
                    views = [chunk] + [random_shift(chunk, config.shift(camera), generator)
                                       for _ in range(config.copies)]
                    feats = [net.camera_feature(camera, v) for v in views]  # (b, D) each
                    out.append(torch.stack(feats, dim=1))  # (b, 1 + copies, D)
                group.create_dataset(camera, data=torch.cat(out).numpy())
            progress(i + 1, len(info.demos), demo)
        dst.flush()
        image = dst.id.get_file_image()
    write_bytes_atomic(final, image)
    summary = {"features": FEATURES_FILE, "demos": len(info.demos), "copies": config.copies,
               "cameras": list(net.cfg.cameras), "dim": net.cfg.image_feat_dim}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return out_dir


STAGE = Stage("features", FeaturesConfig, run, inputs=("dataset", "base"))
