"""The train step: 1 device == 8 devices (sharded jit, 3 steps of RangeFormer's and CENet's
recipes) == 8 devices (pmap), compiled once, OneCycle shape, optimizer masks, config
validation. (That the step compiles once over batches is checked by test_train_loop's
dispatch test, on the shared run's program.)"""

import functools
import itertools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import REFERENCE_PEERS, load_reference

from configs import kitti
from rangeformer_jax import config as config_lib
from rangeformer_jax import distributed, models, train


def small_config():
    c = kitti.get_config("test")
    c.data.height, c.data.width = 16, 64
    c.optim.name = "sgd"
    c.optim.momentum = 0.0
    c.optim.learning_rate = 0.05
    c.optim.grad_clip = 0.0
    c.optim.batch_size = 8
    c.schedule.name = "constant"
    # Dropout / drop path draw different masks per device under pmap: off for equality.
    c.model.overrides = {"drop_path_rate": 0.0, "head_dropout": 0.0}
    return c


def fake_batch(b=8, h=16, w=64, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.standard_normal((b, h, w, 6)).astype(np.float32)
    label = rng.integers(0, 20, (b, h, w)).astype(np.int32)
    img[label == 0] = 0.0  # empty pixels are zero and ignored, as in the pipeline
    return {"range_image": img, "label": label}


def recipe_config(network: str):
    """The test variant of a network with its own recipe: RangeFormer's (configs/kitti.py:
    AdamW, OneCycle with beta1 cycled, clipping, CE + Lovász + boundary + dice on every
    head) or CENet's (configs/kitti_cenet.py: SGD on every parameter, cosine warm restarts,
    CENet's boundary loss and clamped CE), float32, batch 8 of 16 x 64."""
    from configs import kitti_cenet

    c = kitti_cenet.get_config("variant=test") if network == "cenet" else kitti.get_config("test")
    c.data.height, c.data.width, c.data.str_views = 16, 64, 1
    c.model.dtype, c.model.remat = "float32", False
    if network == "rangeformer":  # dropout / drop path draw per-device masks
        c.model.overrides = {"drop_path_rate": 0.0, "head_dropout": 0.0}
    c.optim.batch_size = 8
    return c


@pytest.mark.slow  # two compiles of each recipe's step
@pytest.mark.parametrize("network", ["rangeformer", "cenet"])
def test_eight_devices_follow_the_one_device_trajectory(network):
    """3 steps of a recipe's step sharded over 8 devices (BatchNorm statistics of the global
    batch, as the sharded jit computes them; RangeFormer also under pmap, where BatchNorm
    reduces over the mapped axis) against 1 device: every step's loss within
    1e-4, every parameter and BatchNorm statistic within 1e-3 of the tensor's scale.
    (3 steps of 8 x 32 images: a sharded step on 8 fake CPU devices runs about 50x slower
    than on one, and what is compared does not depend on the length or the size.)"""
    steps, h, w = 3, 8, 32
    c = recipe_config(network)
    c.data.height, c.data.width = h, w
    model = models.build(c.model)
    tx = train.make_optimizer(c, steps, steps_per_epoch=3)
    batches = [fake_batch(h=h, w=w, seed=i) for i in range(steps)]

    def run(n):
        cfg = c.copy_and_resolve_references()
        cfg.mesh.data = n
        mesh = train.make_mesh(cfg)
        state, shardings = train.create_train_state(cfg, model, tx, mesh)
        start = jax.device_get(state.params)
        step = train.make_train_step(cfg, model, tx, mesh, shardings)
        losses = []
        for b in batches:
            state, m = step(state, train.shard_batch(b, mesh))
            losses.append(float(m["loss"]))
        return np.asarray(losses), jax.device_get(state), start

    def run_pmap():
        # pmap: the model reduces BatchNorm statistics over the axis, the step all-gathers
        # outputs and targets (the global-batch loss) and averages gradients.
        pmodel = models.build(c.model, axis_name="batch")
        mesh1 = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("data",))
        state = jax.device_get(train.create_train_state(c, model, tx, mesh1)[0])
        n = jax.device_count()
        state = jax.tree.map(lambda x: np.broadcast_to(x, (n,) + np.shape(x)), state)
        # laid out over the devices as the step's outputs are: numpy inputs would make the
        # second call trace the step again (pmap keys its trace on the input sharding)
        over = jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))
        state = jax.device_put(
            state, jax.sharding.NamedSharding(over, jax.sharding.PartitionSpec("batch"))
        )
        step = jax.pmap(
            functools.partial(
                train.train_step, model=pmodel, tx=tx, loss_config=c.loss, axis_name="batch"
            ),
            axis_name="batch",
        )
        losses = []
        for b in batches:
            state, m = step(state, {k: v.reshape((n, -1) + v.shape[1:]) for k, v in b.items()})
            losses.append(float(np.asarray(m["loss"])[0]))
        return np.asarray(losses), jax.tree.map(lambda x: x[0], jax.device_get(state)), None

    l1, s1, start = run(1)
    runs = {"sharded jit on 8": run(8)}
    if network == "rangeformer":
        runs["pmap on 8"] = run_pmap()
    rel = lambda a, b: float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))
    for (how, (l8, s8, _)), name in itertools.product(runs.items(), ("params", "batch_stats")):
        np.testing.assert_allclose(l8, l1, rtol=1e-4, err_msg=how)
        diffs = jax.tree_util.tree_leaves_with_path(
            jax.tree.map(rel, getattr(s8, name), getattr(s1, name))
        )
        # The attention's key bias adds q.b to every logit of a query: the softmax over keys
        # does not see it, so its gradient is zero up to rounding, which AdamW normalises
        # into lr-sized steps of either sign. No two summation orders agree on it, and
        # it does not change the function (the losses above).
        worst = max(v for k, v in diffs if "['key']['bias']" not in jax.tree_util.keystr(k))
        assert worst <= 1e-3, (how, name, worst)
    moved = max(jax.tree.leaves(jax.tree.map(rel, s1.params, start)))
    assert moved > 1e-3  # the trajectory went somewhere: equality is not "nothing happened"
    assert l1[-1] != l1[0]


def test_onecycle_schedule_shape():
    c = small_config()
    c.schedule.name = "onecycle"
    c.optim.learning_rate = 1e-3
    sched = train.learning_rate_schedule(c, 1000)
    lrs = np.array([sched(i) for i in range(0, 1001, 10)])
    peak = int(np.argmax(lrs)) * 10
    assert abs(peak - 300) <= 10  # pct_start 0.3
    np.testing.assert_allclose(lrs.max(), 1e-3, rtol=1e-3)
    np.testing.assert_allclose(lrs[0], 1e-3 / 25, rtol=1e-3)
    np.testing.assert_allclose(lrs[-1], 1e-3 / 25 / 1e4, rtol=1e-2)
    assert (np.diff(lrs[: peak // 10]) > 0).all() and (np.diff(lrs[peak // 10 :]) <= 0).all()


@pytest.mark.parity
@pytest.mark.parametrize("n", [1000, 7])
def test_onecycle_adamw_matches_pytorch_step_for_step(n):
    """lr and beta1 at every update against torch's OneCycleLR (defaults, momentum cycled)
    driving AdamW, and the parameters after the updates (no clipping)."""
    torch = pytest.importorskip("torch")
    c = small_config()
    c.optim.name, c.optim.learning_rate, c.optim.grad_clip = "adamw", 1e-3, 0.0
    c.schedule.name = "onecycle"
    lr_s, b1_s = train.learning_rate_schedule(c, n), train.momentum_schedule(c, n)
    w0 = np.linspace(-1, 1, 6, dtype=np.float32).reshape(2, 3)
    wt = torch.nn.Parameter(torch.tensor(w0))
    opt = torch.optim.AdamW([wt], lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=n)
    tx = train.make_optimizer(c, n)
    params = {"kernel": jnp.asarray(w0)}
    state = tx.init(params)
    rng = np.random.default_rng(0)
    for k in range(n):
        g = rng.standard_normal((2, 3)).astype(np.float32)
        group = opt.param_groups[0]
        np.testing.assert_allclose(float(lr_s(k)), group["lr"], rtol=1e-4, atol=1e-10)  # f32
        np.testing.assert_allclose(float(b1_s(k)), group["betas"][0], rtol=1e-6)
        wt.grad = torch.tensor(g)
        opt.step()
        sched.step() if k < n - 1 else None  # torch raises past total_steps
        upd, state = tx.update({"kernel": jnp.asarray(g)}, state, params)
        params = optax.apply_updates(params, upd)
    np.testing.assert_allclose(params["kernel"], wt.detach().numpy(), rtol=1e-4, atol=1e-6)


def _peer_module(name: str):
    return load_reference(REFERENCE_PEERS / "cenet" / name, f"cenet_{pathlib.Path(name).stem}")


def _lr_curves(config, steps: int, steps_per_epoch: int, opt, sched):
    """(ours, theirs): the lr of every update of a run, our schedule's (jitted over all
    steps) and the torch scheduler's, read before each optimizer step and stepped after it
    as CENet's trainer does."""
    fn = train.learning_rate_schedule(config, steps, steps_per_epoch)
    ours = np.asarray(jax.jit(jax.vmap(fn))(jnp.arange(steps)))
    theirs = []
    for _ in range(steps):
        theirs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return ours, np.asarray(theirs)


@pytest.mark.parity
@pytest.mark.parametrize(
    "epochs,steps_per_epoch,first,mult,warmup,gamma",
    [
        (100, 23, 50.0, 1, 1.0, 1.0),  # senet-512.yml: two 50-epoch cycles
        (31, 7, 4.0, 2, 1.0, 0.5),  # growing cycles, decaying peaks
        (12, 5, 3.0, 1, 0.0, 0.8),  # no warm-up
        (9, 11, 2.0, 3, 0.4, 1.0),  # a warm-up of part of an epoch
    ],
)  # fmt: skip
def test_cosine_restarts_equals_cenets_scheduler_at_every_step(
    epochs, steps_per_epoch, first, mult, warmup, gamma
):
    """The lr of every update of a whole run against CENet's CosineAnnealingWarmUpRestarts
    built as its trainer builds it (periods in batches) and stepped after every batch."""
    torch = pytest.importorskip("torch")
    cosine = _peer_module("cosine.py")
    c = small_config()
    c.optim.name, c.optim.learning_rate = "sgd", 0.01
    s = c.schedule
    s.name, s.min_lr, s.first_cycle_epochs, s.cycle_mult = "cosine_restarts", 1e-4, first, mult
    s.warmup_epochs, s.gamma = warmup, gamma
    w = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([w], lr=1e-4, momentum=0.9, weight_decay=1e-4)
    sched = cosine.CosineAnnealingWarmUpRestarts(
        opt, T_0=int(first * steps_per_epoch), T_mult=mult, eta_max=0.01,
        T_up=int(warmup * steps_per_epoch), gamma=gamma,
    )  # fmt: skip
    ours, theirs = _lr_curves(c, epochs * steps_per_epoch, steps_per_epoch, opt, sched)
    np.testing.assert_allclose(ours, theirs, rtol=2e-6, atol=1e-9)
    assert max(theirs) == pytest.approx(0.01)  # the peak is reached


@pytest.mark.parametrize("name", ["kitti_cenet", "kitti_fidnet"])
def test_peer_configs_take_senet_512s_schedule(name):
    import importlib

    yaml = pytest.importorskip("yaml")
    path = REFERENCE_PEERS / "cenet" / "senet-512.yml"
    if not path.exists():
        pytest.skip(f"CENet's senet-512.yml not found at {path}")
    train_cfg = yaml.safe_load(path.read_text())["train"]
    assert train_cfg["scheduler"] == "consine"
    want = train_cfg["consine"]
    c = importlib.import_module(f"configs.{name}").get_config(None)
    s = c.schedule
    got = dict(min_lr=s.min_lr, max_lr=c.optim.learning_rate, first_cycle=s.first_cycle_epochs,
               cycle=s.cycle_mult, wup_epochs=s.warmup_epochs, gamma=s.gamma)  # fmt: skip
    assert s.name == "cosine_restarts" and got == want
    assert c.train.num_epochs == train_cfg["max_epochs"]
    assert c.optim.momentum == train_cfg["momentum"]


@pytest.mark.parity
@pytest.mark.parametrize(
    "epochs,steps_per_epoch,warmup,lr_decay",
    [(6, 23, 1.0, 0.99), (5, 7, 0.5, 0.9), (4, 9, 0.0, 0.5), (3, 4, 2.0, 0.95)],
)
def test_warmup_decay_equals_cenets_scheduler_at_every_step(
    epochs, steps_per_epoch, warmup, lr_decay
):
    """The lr of every update against CENet's warmupLR built as its trainer builds it
    (warm-up in batches, decay lr_decay^(1 / steps_per_epoch)) and stepped every batch."""
    torch = pytest.importorskip("torch")
    warmup_lr = _peer_module("warmupLR.py")
    c = small_config()
    c.optim.name, c.optim.learning_rate = "sgd", 0.01
    c.schedule.name, c.schedule.warmup_epochs, c.schedule.lr_decay = (
        "warmup_decay",
        warmup,
        lr_decay,
    )
    w = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([w], lr=0.01, momentum=0.9, weight_decay=1e-4)
    sched = warmup_lr.warmupLR(
        opt, lr=0.01, warmup_steps=int(warmup * steps_per_epoch), momentum=0.9,
        decay=lr_decay ** (1 / steps_per_epoch),
    )  # fmt: skip
    ours, theirs = _lr_curves(c, epochs * steps_per_epoch, steps_per_epoch, opt, sched)
    np.testing.assert_allclose(ours, theirs, rtol=2e-6, atol=1e-9)


def test_cosine_restarts_needs_the_epoch_length():
    c = small_config()
    for name in ("cosine_restarts", "warmup_decay"):
        c.schedule.name = name
        with pytest.raises(ValueError, match="steps_per_epoch"):
            train.learning_rate_schedule(c, 100)


def test_sgd_weight_decay_is_coupled_like_torch():
    c = small_config()
    c.optim.weight_decay, c.optim.momentum = 0.1, 0.9
    tx = train.make_optimizer(c, 10)
    p = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}
    zero = jax.tree.map(jnp.zeros_like, p)
    upd, _ = tx.update(zero, tx.init(p), p)
    np.testing.assert_allclose(upd["kernel"], -0.05 * 0.1 * np.ones((2, 2)), rtol=1e-6)
    assert float(jnp.abs(upd["bias"]).max()) == 0.0  # no decay on biases


def test_weight_decay_skips_biases_and_norms():
    c = small_config()
    c.optim.name = "adamw"
    c.optim.weight_decay = 0.5
    c.schedule.name = "constant"
    tx = train.make_optimizer(c, 10)
    params = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}
    zero = jax.tree.map(jnp.zeros_like, params)
    upd, _ = tx.update(zero, tx.init(params), params)
    assert float(jnp.abs(upd["bias"]).max()) == 0.0
    assert float(jnp.abs(upd["kernel"]).max()) > 0.0
    # clipping is in the chain
    c.optim.grad_clip = 1.0
    tx = train.make_optimizer(c, 10)
    big = {"kernel": jnp.full((2, 2), 100.0), "bias": jnp.zeros((2,))}
    u, _ = tx.update(big, tx.init(params), params)
    assert np.isfinite(optax.global_norm(u))


@pytest.mark.parametrize("name, clip", [("adamw", 0.0), ("adamw", 1.0), ("sgd", 0.0)])
def test_flat_update_equals_optax_leaf_by_leaf(name, clip):
    """The flat-vector update against the same optax chain run leaf by leaf: the same
    state layout (checkpoints are unchanged), equal updates and states after 3 steps; bit
    for bit without clipping, within rounding with it (the global norm adds in another
    order). Leaves of two dtypes and both weight-decay groups."""
    c = small_config()
    c.optim.name, c.optim.grad_clip, c.optim.weight_decay = name, clip, 0.1
    c.optim.momentum = 0.9
    rng = np.random.default_rng(0)
    params = {
        "conv": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 2, 4)), jnp.float32)},
        "norm": {"scale": jnp.ones((4,)), "bias": jnp.zeros((4,), jnp.bfloat16)},
        "head": jnp.asarray(rng.normal(size=(4, 5)), jnp.bfloat16),
    }
    flat = train.make_optimizer(c, 10)
    leafwise = train.make_optimizer(c, 10, leafwise=True)
    s_flat = s_leaf = flat.init(params)
    assert jax.tree.structure(s_flat) == jax.tree.structure(leafwise.init(params))
    p_flat = p_leaf = params
    for _ in range(3):
        g = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), x.dtype), params)
        u_flat, s_flat = jax.jit(flat.update)(g, s_flat, p_flat)
        u_leaf, s_leaf = jax.jit(leafwise.update)(g, s_leaf, p_leaf)
        p_flat, p_leaf = optax.apply_updates(p_flat, u_flat), optax.apply_updates(p_leaf, u_leaf)
    assert jax.tree.structure(s_flat) == jax.tree.structure(s_leaf)
    for a, b in zip(
        jax.tree.leaves((p_flat, s_flat)), jax.tree.leaves((p_leaf, s_leaf)), strict=True
    ):
        assert a.dtype == b.dtype and a.shape == b.shape
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        if clip:
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
        else:
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda c: setattr(c.data, "width", 60), "divisible by 8"),
        (lambda c: setattr(c.data, "str_views", 3), "not divisible by data.str_views"),
        (lambda c: setattr(c.optim, "batch_size", 7), "not divisible by the 8 devices"),
        (lambda c: setattr(c.model, "variant", "huge"), "choose from"),
        (lambda c: setattr(c.optim, "name", "lamb"), "adamw or sgd"),
        (lambda c: setattr(c.ckpt, "every_steps", 0), r"ckpt.every_steps=0 must be positive"),
        (lambda c: setattr(c.train, "log_every", 0), r"train.log_every=0 must be positive"),
        (lambda c: setattr(c.model, "panoptic", True), "needs config.data.panoptic=True"),
        (lambda c: setattr(c.eval, "max_scans", 0), "max_scans=0"),
        (lambda c: setattr(c.data, "dataset", "kitti"), "data.dataset='kitti': choose from"),
        (
            lambda c: c.data.__setattr__("hieght", 64),
            "data.hieght is not a known key; did you mean data.height",
        ),
    ],
)
def test_config_errors_before_compiling(change, match):
    c = small_config()
    change(c)
    with pytest.raises(config_lib.ConfigError, match=match):
        config_lib.validate_config(c, num_devices=8)


def test_config_wrong_type_and_unknown_key():
    c = small_config()
    c.data.unlock() if hasattr(c.data, "unlock") else None
    with pytest.raises(TypeError):
        c.optim.batch_size = "eight"  # ConfigDict keeps types
    c.lock()
    with pytest.raises(AttributeError, match="batch_sise"):
        c.optim.batch_sise = 8


def test_distributed_options_from_the_config_then_the_environment():
    mesh = config_lib.mesh_config()
    timeouts = {"initialization_timeout": 300, "heartbeat_timeout_seconds": 100}
    assert distributed.options(mesh, {}) == timeouts
    env = {"JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "2", "JAX_COORDINATOR_ADDRESS": "h:1"}
    want = {**timeouts, "num_processes": 4, "process_id": 2, "coordinator_address": "h:1"}
    assert distributed.options(mesh, env) == want
    mesh.update(coordinator_address="127.0.0.1", process_id=1, heartbeat_timeout_s=7)
    got = distributed.options(mesh, env)
    assert got["coordinator_address"] == "127.0.0.1:8476"  # coordinator_port
    assert (got["process_id"], got["num_processes"], got["heartbeat_timeout_seconds"]) == (1, 4, 7)
    with pytest.raises(distributed.DistributedError, match="JAX_PROCESS_ID='x'"):
        distributed.options(config_lib.mesh_config(), {"JAX_PROCESS_ID": "x"})
    with pytest.raises(distributed.DistributedError, match=r"id 4 of 4 processes"):
        distributed.options(config_lib.mesh_config(), {**env, "JAX_PROCESS_ID": "4"})
    with pytest.raises(distributed.DistributedError, match="expected HOST:PORT"):
        distributed.options(config_lib.mesh_config(), {"JAX_COORDINATOR_ADDRESS": "h:port"})


def test_equal_settings_reuse_one_jitted_program_and_others_do_not():
    """make_forward / make_optimizer / make_train_step give the function already built for
    equal settings (a second run or Predictor traces nothing again), a new one for any
    setting that changes the program."""
    c = small_config()
    c.mesh.data = 1
    model, mesh = models.build(c.model), train.make_mesh(c)
    assert models.make_forward(models.build(c.model)) is models.make_forward(model)
    other = c.copy_and_resolve_references()
    other.model.dtype = "bfloat16"
    assert models.make_forward(models.build(other.model)) is not models.make_forward(model)
    assert models.make_forward(model, "onednn") is not models.make_forward(model, "xla")
    tx = train.make_optimizer(c, 10)
    assert train.make_optimizer(c.copy_and_resolve_references(), 10) is tx
    assert train.make_optimizer(c, 11) is not tx  # the schedule's length is in the program
    other = c.copy_and_resolve_references()
    other.optim.learning_rate = 0.1
    assert train.make_optimizer(other, 10) is not tx
    shardings = jax.tree.map(
        lambda _: jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()),
        jax.eval_shape(lambda: train.init_state(model, tx, jax.random.key(0), (1, 16, 64, 6))),
    )
    step = train.make_train_step(c, model, tx, mesh, shardings)
    assert train.make_train_step(c, models.build(c.model), tx, mesh, shardings) is step
    other = c.copy_and_resolve_references()
    other.loss.lovasz_weight = 0.5 + float(c.loss.lovasz_weight)
    assert train.make_train_step(other, model, tx, mesh, shardings) is not step
    assert train.make_train_step(c, model, train.make_optimizer(c, 11), mesh, shardings) is not step
