"""Models released by FIDNet's / CENet's, RangeNet++'s (lidar-bonnetal: DarkNet21 / 53,
SqueezeSeg / V2, with and without CRF) and SalsaNext's authors (or trained with their code)
as workdirs of ours, so that `--mode=eval`, `--mode=predict` and `inference.Predictor` run
them as they run our own.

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

A lidar-bonnetal or SalsaNext model is a directory (:func:`read_model_dir`); the workdir's
config then takes its arch_cfg.yaml's input channels, output stride, CRF, image size, field
of view and kNN settings (:func:`arch_settings`) over configs/released.py's.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections
import numpy as np

from rangeformer_jax import checkpoint, distributed, models, pretrained, train
from rangeformer_jax import config as config_lib
from rangeformer_jax.data import storage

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
    path, workdir = storage.path(path), storage.path(workdir)
    if storage.is_url(path) and not path.exists():
        storage.check_bucket(path)
        raise FileNotFoundError(f"{path}: no such checkpoint file or model directory")
    with storage.local_copy(path) as local:  # torch.load and yaml read local files
        try:
            obj, state_dict, config, found = _read_release(config, local)
        except pretrained.WeightsError as e:
            raise pretrained.WeightsError(str(e).replace(str(local), str(path))) from None
    heads = [v.shape[0] for k, v in state_dict.items()
             if k.endswith(("semantic_output.bias", "head.1.bias", "logits.bias"))]  # fmt: skip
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
    storage.makedirs(workdir)
    mesh = train.make_mesh(config)
    tx = train.make_optimizer(config, train.total_steps(config, 1), 1)
    # the file's tensors as read above: not read a second time
    state, _, report = train.initial_state(
        config, models.build(config.model), tx, mesh, workdir, state_dict=state_dict, strict=True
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
        storage.write_text(workdir / INFO_FILE, json.dumps(info, indent=2) + "\n")
    return info


def _read_release(config, path: pathlib.Path):
    """(the file's object, its tensors, the config, the network) of a local checkpoint
    file or model directory."""
    if path.is_dir():  # a lidar-bonnetal or SalsaNext model directory
        return read_model_dir(config, path)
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
    return obj, state_dict, config, found


# ------------------------------------------------ lidar-bonnetal and SalsaNext model dirs
# The files of a lidar-bonnetal model directory (its Segmentator's save_checkpoint) and the
# prefix of their tensors in the Segmentator's own state dict.
BONNETAL_FILES = {"backbone": "backbone.", "segmentation_decoder": "decoder.",
                  "segmentation_head": "head."}  # fmt: skip
BONNETAL_CRF = "segmentation_CRF"
SALSANEXT_FILE = "SalsaNext"
# arch config backbone name -> (model.name, model.variant); darknet's variant by its layers
_BACKBONES = {"squeezeseg": ("squeezeseg", "squeezeseg"),
              "squeezesegV2": ("squeezeseg", "squeezesegV2")}  # fmt: skip


def _yaml(path: pathlib.Path) -> dict:
    import yaml

    if not path.is_file():
        raise pretrained.WeightsError(f"{path}: no such file (a released model directory has it)")
    try:
        out = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise pretrained.WeightsError(f"{path}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(out, dict):
        raise pretrained.WeightsError(f"{path}: not a YAML mapping")
    return out


def _get(d: dict, path: str, source: pathlib.Path):
    node = d
    for key in path.split("."):
        if not isinstance(node, dict) or key not in node:
            raise pretrained.WeightsError(f"{source}: no {path}")
        node = node[key]
    return node


def arch_settings(arch: dict, source: pathlib.Path, network: str) -> dict:
    """{"model": ..., "data": ..., "inference": ...} config values of an arch_cfg.yaml
    (lidar-bonnetal's, or SalsaNext's released one): the network and its variant, the
    input channels (``input_depth``), output stride, BatchNorm momentum, dropouts, the CRF
    (``post.CRF``), the image size and field of view (``dataset.sensor``) and the kNN
    post-processing (``post.KNN``). Raises WeightsError for what we do not run: sensor
    statistics other than RangeNet++'s (``data.normalization = "rangenet"``), a
    non-spherical projection."""
    sensor = _get(arch, "dataset.sensor", source)
    means = [float(v) for v in _get(sensor, "img_means", source)]
    stds = [float(v) for v in _get(sensor, "img_stds", source)]
    from rangeformer_jax.data import datasets

    mean, std = datasets.NORMALIZATIONS["rangenet"]
    order = (3, 0, 1, 2, 4)  # theirs: range, x, y, z, remission
    if not (np.allclose(means, mean[list(order)]) and np.allclose(stds, std[list(order)])):
        raise pretrained.WeightsError(
            f"{source}: img_means {means} / img_stds {stds} are not RangeNet++'s "
            "(data.normalization='rangenet' has those only)"
        )
    if sensor.get("type", "spherical") != "spherical":
        raise pretrained.WeightsError(f"{source}: sensor type {sensor['type']!r}: spherical only")
    img = _get(sensor, "img_prop", source)
    model: dict = {"overrides": {}}
    o = model["overrides"]
    if network == "salsanext":
        model.update(name="salsanext", variant="base")
    else:
        bb = _get(arch, "backbone", source)
        name = str(bb.get("name"))
        if name == "darknet":
            layers = int(_get(bb, "extra.layers", source))
            model.update(name="rangenet", variant=f"darknet{layers}")
        elif name in _BACKBONES:
            model["name"], model["variant"] = _BACKBONES[name]
        else:
            raise pretrained.WeightsError(
                f"{source}: backbone {name!r}: one of darknet, {', '.join(_BACKBONES)}"
            )
        depth = _get(bb, "input_depth", source)
        channels = ([0] if depth.get("range") else []) + ([1, 2, 3] if depth.get("xyz") else [])
        channels += [4] if depth.get("remission") else []
        o["input_channels"] = tuple(channels)
        o["output_stride"] = int(_get(bb, "OS", source))
        if "bn_d" in bb:
            o["bn_momentum"] = float(bb["bn_d"])
        o["dropout"] = float(bb.get("dropout", 0.0))
        o["head_dropout"] = float(_get(arch, "head.dropout", source))
        crf = (arch.get("post") or {}).get("CRF") or {}
        o["crf"] = bool(crf.get("use"))
        if o["crf"]:
            p = _get(crf, "params", source)
            o["crf_iter"] = int(p["iter"])
            o["crf_window"] = (int(p["lcn_size"]["h"]), int(p["lcn_size"]["w"]))
            o["crf_sigma"] = o["crf_coef"] = float(p["xyz_coef"])  # their layer's sigma
    knn = (arch.get("post") or {}).get("KNN") or {}
    inference = {"postprocess": "knn" if knn.get("use") else "none"}
    if knn.get("use"):
        k = knn["params"]
        inference.update(knn_k=int(k["knn"]), knn_window=int(k["search"]),
                         knn_sigma=float(k["sigma"]), knn_cutoff=float(k["cutoff"]))  # fmt: skip
    data = {"height": int(img["height"]), "width": int(img["width"]),
            "fov_up": float(sensor["fov_up"]), "fov_down": float(sensor["fov_down"])}  # fmt: skip
    return {"model": model, "data": data, "inference": inference}


def _check_classes(data_cfg: dict, source: pathlib.Path, num_classes: int) -> None:
    inv = _get(data_cfg, "learning_map_inv", source)
    if len(inv) != num_classes:
        raise pretrained.WeightsError(
            f"{source}: {len(inv)} classes in learning_map_inv, the config's model has "
            f"{num_classes}"
        )


def read_model_dir(config, path: pathlib.Path):
    """(the file object whose epoch / info released.json keeps, the state dict in the
    convert.convert_classic naming, the config with arch_cfg.yaml's settings, network) of a
    lidar-bonnetal model directory (``backbone``, ``segmentation_decoder``,
    ``segmentation_head`` [+ ``segmentation_CRF``], ``arch_cfg.yaml``, ``data_cfg.yaml``)
    or a SalsaNext one (``SalsaNext``: its trainer's ``{"epoch", "state_dict", ...}``,
    ``arch_cfg.yaml``, ``data_cfg.yaml``). Every file is read with weights_only."""
    arch = _yaml(path / "arch_cfg.yaml")
    data_cfg = _yaml(path / "data_cfg.yaml")
    if (path / SALSANEXT_FILE).is_file():
        network, obj = "salsanext", pretrained.read_torch_file(path / SALSANEXT_FILE)
        state_dict = pretrained.tensors_of(obj, path / SALSANEXT_FILE)
    elif (path / "backbone").is_file():
        obj, state_dict = None, {}
        files = dict(BONNETAL_FILES)
        crf = bool(((arch.get("post") or {}).get("CRF") or {}).get("use"))
        if crf:
            files[BONNETAL_CRF] = "CRF."
        for name, prefix in files.items():
            f = path / name
            if not f.is_file():
                raise pretrained.WeightsError(f"{f}: no such file (arch_cfg.yaml needs it)")
            state_dict.update({prefix + k: v for k, v in pretrained.tensors_of(
                pretrained.read_torch_file(f), f).items()})  # fmt: skip
        network = "bonnetal"
    else:
        raise pretrained.WeightsError(
            f"{path}: neither a lidar-bonnetal model directory (backbone, ...) nor a "
            f"SalsaNext one ({SALSANEXT_FILE})"
        )
    settings = arch_settings(arch, path / "arch_cfg.yaml", network)
    name = settings["model"]["name"]
    if name != config.model.name:
        raise pretrained.WeightsError(
            f"{path}: a {name} ({settings['model']['variant']}) model, but the config builds "
            f"{config.model.name} (use configs/released.py:{settings['model']['variant']})"
        )
    _check_classes(data_cfg, path / "data_cfg.yaml", int(config.model.num_classes))
    _check_crf_settings(state_dict, settings["model"]["overrides"], path)
    config = ml_collections.ConfigDict(config.to_dict())
    differ = []
    for group, values in settings.items():
        for key, value in values.items():
            if key == "overrides":
                config.model.overrides = ml_collections.ConfigDict(
                    {**config.model.overrides.to_dict(), **value}
                )
                continue
            if config[group][key] != value:
                differ.append(f"{group}.{key}={value!r} (the config: {config[group][key]!r})")
            config[group][key] = value
    config.model.peer_input = True
    config.data.normalization = "rangenet"
    if differ:
        print(f"{path}/arch_cfg.yaml: " + ", ".join(differ) + "; eval / predict need the same")
    return obj, state_dict, config, name


def _check_crf_settings(state_dict, overrides: dict, path: pathlib.Path) -> None:
    """The CRF file's frozen settings (iter, lcn_size) equal arch_cfg.yaml's."""
    if not overrides.get("crf"):
        return
    got = {k: np.asarray(state_dict[f"CRF.{k}"]).tolist() for k in ("iter", "lcn_size")
           if f"CRF.{k}" in state_dict}  # fmt: skip
    want = {"iter": overrides["crf_iter"], "lcn_size": list(overrides["crf_window"])}
    for k, v in got.items():
        if v != want[k]:
            raise pretrained.WeightsError(
                f"{path}/{BONNETAL_CRF}: {k}={v}, arch_cfg.yaml says {want[k]}"
            )
