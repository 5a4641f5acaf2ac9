"""Models released by FIDNet's / CENet's authors (or trained with CENet's code) as workdirs
of ours, so that `--mode=eval`, `--mode=predict` and `inference.Predictor` run them as they
run our own.

    python launch.py --mode=import --config=configs/released.py:cenet \
        --input=/models/SENet_valid_best --workdir=/tmp/cenet_released
    python launch.py --mode=eval --config=configs/released.py:cenet \
        --workdir=/tmp/cenet_released --config.data.root=/data/semantickitti

The file is CENet's trainer checkpoint (``{"epoch", "state_dict", "optimizer", "info",
"scheduler"}``, read safely: ``pretrained.read_torch_file``) or a bare state dict. The
workdir holds the config (configs/released.py: the peers' 5 input channels and
senet-512.yml's normalisation, their activation, 64x512 images, RangeNet++'s kNN with
k=7, S=7, sigma=1, cutoff=2 m as their KNN.py computes it), the converted parameters and
BatchNorm statistics as a step-0 checkpoint (with a fresh optimizer state, so that
`--mode=train` on it fine-tunes), and ``released.json``: the source, its epoch, its
`info` and the conversion report.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections
import numpy as np

from rangeformer_jax import checkpoint, distributed, models, pretrained, train
from rangeformer_jax import config as config_lib

INFO_FILE = "released.json"


def network_of(state_dict) -> str:
    """ "cenet" or "fidnet": CENet's stem starts with a 3x3 conv, FIDNet's with a 1x1."""
    key = next((k for k in state_dict if k.endswith("conv1.conv.weight")), None)
    if key is None:
        raise pretrained.WeightsError("no conv1.conv.weight: not a FIDNet / CENet state dict")
    return "cenet" if tuple(state_dict[key].shape[-2:]) == (3, 3) else "fidnet"


def _scalar(v):
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if hasattr(v, "item") and np.size(v) == 1:
        return np.asarray(v).item()
    return str(v)


def import_checkpoint(config, path, workdir) -> dict:
    """Write WORKDIR from the checkpoint at `path` (module docstring); returns what
    released.json holds. Raises WeightsError for a file of another network or class count,
    and when WORKDIR already has checkpoints (nothing there is overwritten)."""
    path, workdir = pathlib.Path(path), pathlib.Path(workdir)
    obj = pretrained.read_torch_file(path)
    state_dict = pretrained.tensors_of(obj, path)
    try:
        found = network_of(state_dict)
    except pretrained.WeightsError as e:
        raise pretrained.WeightsError(f"{path}: {e}") from None
    if found != config.model.name:
        raise pretrained.WeightsError(
            f"{path}: a {found} checkpoint, but the config builds {config.model.name} "
            f"(use configs/released.py:{found})"
        )
    heads = [v.shape[0] for k, v in state_dict.items() if k.endswith("semantic_output.bias")]
    classes = heads[0] if heads else None
    if classes is not None and classes != config.model.num_classes:
        raise pretrained.WeightsError(
            f"{path}: {classes} classes, the config's model has {config.model.num_classes}"
        )
    if (workdir / checkpoint.CHECKPOINT_DIR).exists() and any(
        (workdir / checkpoint.CHECKPOINT_DIR).iterdir()
    ):
        raise pretrained.WeightsError(f"{workdir}: already holds checkpoints; choose a new workdir")
    config = ml_collections.ConfigDict(config.to_dict())
    config.model.init_from = str(path.absolute())
    config.mesh.data = 1
    config_lib.validate_config(config, 1)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = train.make_mesh(config)
    tx = train.make_optimizer(config, train.total_steps(config, 1), 1)
    state, shardings = train.create_train_state(config, models.build(config.model), tx, mesh)
    # the file's tensors as read above: not read a second time
    state, report = train.init_from(
        config, state, shardings, workdir, state_dict=state_dict, strict=True
    )
    info = {
        "source": str(path.absolute()),
        "network": found,
        "epoch": _scalar(obj.get("epoch")) if isinstance(obj, dict) else None,
        "info": {str(k): _scalar(v) for k, v in dict(obj.get("info") or {}).items()}
        if isinstance(obj, dict)
        else {},
        "conversion": report.strip().splitlines(),
    }
    checkpoint.write_workdir(workdir, state, config)
    if distributed.is_primary():
        (workdir / INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
    return info
