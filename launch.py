r"""Entry point: train, evaluate or predict with a config.

    python launch.py --config=configs/demo.py --workdir=/tmp/demo
    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti \
        --config.data.root=/data/semantickitti --config.optim.batch_size=8
    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti --mode=eval \
        --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti --mode=predict \
        --config.data.root=/data/semantickitti --split=test --output_dir=/tmp/submission
    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti --mode=predict \
        --input='/data/my_scans/*.bin' --output_dir=/tmp/labels
    python launch.py --config=configs/released.py:cenet --workdir=/tmp/cenet --mode=import \
        --input=/models/SENet_valid_best
    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti --mode=export \
        --format=onnx --output_dir=/tmp/deploy

eval / predict take the model from WORKDIR/config.json and the data, eval and inference
groups from --config (a data root that does not exist falls back to the training run's);
--split defaults to the validation split. Both print the settings they used. import makes
a workdir of a FIDNet / CENet checkpoint (rangeformer_jax/released.py). export writes the
workdir's forward as OUTPUT_DIR/model.onnx (--format=onnx: the onnx extra, checked in
onnxruntime before it is written off) or model.jaxexport (--format=stablehlo), or the whole
path from a scan's points to its labels as scan.jaxexport or scan.onnx (--format=
stablehlo_scan / onnx_scan, scans of up to --points points), each with a .json sidecar
(rangeformer_jax/export.py).

Expected errors (a bad config value or key, a missing dataset or workdir) print one line
on stderr and exit with status 2; --verbose (or RANGEFORMER_VERBOSE=1) shows the
traceback. Thin on purpose: everything it does is a library call a notebook can make too.
"""

import logging
import os
import re
import sys

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file(
    "config", None, "Config file (configs/*.py[:arguments]).", lock_config=True
)
flags.DEFINE_string("workdir", None, "Directory for checkpoints, metrics and logs.")
flags.DEFINE_enum(
    "mode", "train", ["train", "eval", "predict", "import", "export", "robustness"], "What to do."
)
flags.DEFINE_string("output_dir", None, "predict: where the label files go; export: the files.")
flags.DEFINE_enum(
    "format",
    "onnx",
    ["onnx", "stablehlo", "stablehlo_scan", "onnx_scan"],
    "export: ONNX or jax.export StableHLO of the forward, or the whole scan path (points to "
    "labels) as either.",
)
flags.DEFINE_integer(
    "points", None, "export --format=*_scan: the most points of a scan.", lower_bound=1
)
flags.DEFINE_integer(
    "batch", None, "export: a fixed batch size (default: ONNX dynamic, StableHLO 1).", lower_bound=1
)
flags.DEFINE_integer("opset", None, "export: the ONNX opset (default: export.ONNX_OPSET).")
flags.DEFINE_string("split", None, "eval/predict: split to run on (default: the val split).")
flags.DEFINE_string(
    "input",
    None,
    "predict: point files to label (a file, folder or glob) instead of a split; import: the "
    "FIDNet / CENet checkpoint.",
)
flags.DEFINE_bool("visualize", False, "eval/predict: also write PNG pictures.")
flags.DEFINE_bool("verbose", False, "Show the traceback of expected errors too.")
flags.mark_flags_as_required(["config", "workdir"])


def _verbose(argv=()) -> bool:
    if os.environ.get("RANGEFORMER_VERBOSE", "") not in ("", "0"):
        return True
    return "--verbose" in argv or (FLAGS.is_parsed() and FLAGS.verbose)


def _fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_flags(argv):
    """absl's parsing, with a typo in a --config.X override named as a person would."""
    try:
        return FLAGS(argv)
    except Exception as e:  # noqa: BLE001 - turned into one line below, or re-raised
        if _verbose(argv):
            raise
        key = _unknown_config_key(argv, e)
        if key is None:
            message = str(e) if isinstance(e, flags.Error) else f"{type(e).__name__}: {e}"
            if "Traceback (most recent call last)" in message:
                # ml_collections wraps an error of the config file with its traceback:
                # the last line is the error itself.
                lines = [x for x in message.splitlines() if x.strip()]
                message = f"--config: {lines[-1].strip()}"
            _fail(message)
        from rangeformer_jax.config import nearest_key

        near = nearest_key(key)
        _fail(f"--config.{key}: no such config key" + (f"; did you mean {near}?" if near else ""))


def _unknown_config_key(argv, err: Exception) -> str | None:
    """The --config.X override that names an undeclared key, if that is what failed."""
    from rangeformer_jax.config import get_config

    declared = get_config()
    for arg in argv[1:]:
        m = re.match(r"--config\.([\w.]+)=", arg)
        if not m:
            continue
        node = declared
        for part in m.group(1).split("."):
            if not hasattr(node, "keys") or part not in node:
                return m.group(1)
            node = node[part]
    return None


def main(argv):
    del argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    # Our progress at INFO; the libraries' (orbax, grain) chatter only from WARNING up.
    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.getLogger("rangeformer_jax").setLevel(logging.INFO)
    try:
        return run(FLAGS)
    except expected_errors() as e:
        if _verbose():
            raise
        _fail(str(e))


def expected_errors() -> tuple[type[Exception], ...]:
    """The exceptions that are one line and exit status 2 (the rest: a traceback)."""
    from rangeformer_jax.config import ConfigError
    from rangeformer_jax.data.semantic_kitti import DataError
    from rangeformer_jax.data.storage import StorageError
    from rangeformer_jax.export import ExportError
    from rangeformer_jax.inference import SensorFitError
    from rangeformer_jax.pretrained import WeightsError

    return (ConfigError, DataError, WeightsError, SensorFitError, ExportError, StorageError,
            FileNotFoundError)  # fmt: skip


def run(f) -> int:
    """The mode's library call; the exit status."""
    if f.mode == "train":
        from rangeformer_jax import train

        train.train_and_evaluate(f.config, f.workdir)
        return 0
    if f.mode == "import":
        if not f.input:
            raise app.UsageError("--mode=import needs --input=CHECKPOINT")
        from rangeformer_jax import released

        info = released.import_checkpoint(f.config, f.input, f.workdir)
        print(f"{f.workdir}: {info['network']} from {info['source']} (epoch {info['epoch']})")
        return 0
    if f.mode == "export":
        if not f.output_dir:
            raise app.UsageError("--mode=export needs --output_dir")
        from rangeformer_jax import export

        if f.format in export.SCAN_FORMATS:  # the Predictor's device program, its settings
            from rangeformer_jax import inference

            predictor = inference.Predictor.from_workdir(f.workdir)
            path = export.export_scan(
                predictor, f.output_dir, f.format, num_points=f.points, opset=f.opset
            )
        else:
            path = export.export_workdir(
                f.workdir, f.output_dir, f.format, batch=f.batch, opset=f.opset
            )
        print(f"{path}: {export.describe(path)}")
        return 0
    cli_keys = set(config_flags.get_override_values(FLAGS["config"]))
    if f.mode == "eval":
        from rangeformer_jax import evaluation

        evaluation.evaluate_workdir(
            f.config, f.workdir, split=f.split, visualize=f.visualize, cli_keys=cli_keys
        )
        return 0
    if f.mode == "robustness":  # Robo3D's corruptions and scores (robustness.py)
        from rangeformer_jax import robustness

        robustness.robustness_workdir(
            f.config, f.workdir, split=f.split, visualize=f.visualize, cli_keys=cli_keys
        )
        return 0
    if not f.output_dir:
        raise app.UsageError("--mode=predict needs --output_dir")
    from rangeformer_jax import predict

    if f.input:
        failures = predict.predict_files(
            f.config, f.workdir, f.input, f.output_dir, visualize=f.visualize, cli_keys=cli_keys
        )
    else:
        failures = predict.predict_workdir(
            f.config, f.workdir, f.output_dir, split=f.split, visualize=f.visualize,
            cli_keys=cli_keys,
        )  # fmt: skip
    return 1 if failures else 0


if __name__ == "__main__":
    from rangeformer_jax.data import allocator

    allocator.reexec_with_hugepages()
    app.run(main, flags_parser=parse_flags)
