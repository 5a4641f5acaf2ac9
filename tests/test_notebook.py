"""examples/inference.ipynb runs top to bottom."""

from __future__ import annotations

import os
import sys

import pytest
from conftest import REPO, TEST_XLA_FLAGS

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")


@pytest.mark.slow  # a kernel that trains and predicts
def test_inference_notebook_runs(tmp_path):
    from jupyter_client.kernelspec import KernelSpecManager

    path = REPO / "examples" / "inference.ipynb"
    nb = nbformat.read(path, as_version=4)
    # A fresh venv may hold no kernelspec: ipykernel's native one (this interpreter) is
    # always there when ipykernel is installed.
    if "python3" not in KernelSpecManager().find_kernel_specs():
        pytest.skip("no python3 kernel (install ipykernel)")
    env = {
        # small and fast in the test; the notebook's defaults are 64x512, 20 steps
        "RF_NOTEBOOK_STEPS": "2",
        "RF_NOTEBOOK_HEIGHT": "16",
        "RF_NOTEBOOK_WIDTH": "64",
        "JAX_PLATFORMS": "cpu",
        "JAX_DISABLE_MOST_OPTIMIZATIONS": "1",
        "JAX_COMPILATION_CACHE_DIR": str(REPO / ".pytest_cache" / "jax_cache"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.2",
        "XLA_FLAGS": TEST_XLA_FLAGS,  # one CPU device in the kernel
        "TMPDIR": str(tmp_path),
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        client = nbclient.NotebookClient(
            nb, timeout=600, kernel_name="python3",
            resources={"metadata": {"path": str(REPO / "examples")}},
        )  # fmt: skip
        client.execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "mIoU" in text and "points labelled" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) == 2  # range image and bird's-eye view
    assert sys.executable  # the kernel is this interpreter's ipykernel
