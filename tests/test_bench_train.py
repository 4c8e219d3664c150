"""`python -m occjax.bench train`: smoke run, missing-torch exit, what is timed (occjax's own train
step, one interleaved loop), the cost helpers and the PyTorch twin network."""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from occjax import models
from occjax import train as occ_train
from occjax.bench import flops, torch_pointnet, train_dgcnn, train_steps
from occjax.bench import train as bench
from occjax.models import PointNet, feature_transform_regularizer

needs_torch = pytest.mark.skipif(
    not bench.torch_available(), reason="PyTorch not installed (optional extra: make install-bench)"
)


def test_missing_torch_exits_2_with_install_hint(monkeypatch, capsys):
    monkeypatch.setattr(bench, "torch_available", lambda: False)
    assert bench.main(["--json", "--steps", "1"]) == 2
    assert "make install-bench" in capsys.readouterr().err


def test_parse_args_presets():
    small = bench.parse_args(["--preset", "small"])
    assert (small.batch, small.points, small.input_dim, small.width) == (32, 512, 4, 0.25)
    full = bench.parse_args(["--width", "0.5", "--batch", "8"])
    assert (full.batch, full.points, full.input_dim, full.width) == (8, 512, 4, 0.5)
    assert (full.model, full.k) == ("pointnet", 20)
    dg = bench.parse_args(["--model", "dgcnn", "--k", "8"])
    assert (dg.model, dg.k) == ("dgcnn", 8)
    for bad in (["--steps", "0"], ["--model", "pointnet++"], ["--k", "0"]):
        with pytest.raises(SystemExit):
            bench.parse_args(bad)


def test_largest_matmul_and_its_peak():
    def f(a, b, c):
        return (a @ b).sum() + jnp.einsum("bij,bjk->bik", c, c).sum()

    a, b, c = jnp.ones((64, 32)), jnp.ones((32, 48)), jnp.ones((3, 16, 16))
    cost = flops.step_cost(jax.jit(f), a, b, c)
    assert cost["flops"] > 0
    spec = cost["matmul"]
    assert (spec["lhs"], spec["rhs"], spec["flops"]) == ((64, 32), (32, 48), 2 * 64 * 48 * 32)
    text = jax.jit(lambda c: jnp.einsum("bij,bjk->bik", c, c)).lower(c).as_text()
    batched = flops.largest_matmul(text)
    assert (batched["lhs_batch"], batched["flops"]) == ((0,), 2 * 3 * 16 * 16 * 16)
    assert flops.matmul_peak_gflops(spec, seconds=0.05) > 0
    assert flops.peak_dtype_str(spec) == "f32 x f32 -> f32"
    # the names the bench CLI module has always exported
    assert (bench.step_cost, bench.largest_matmul) == (flops.step_cost, flops.largest_matmul)


def _check_cost_fields(out):
    assert out["flops_per_step"] > 0 and out["gflops_per_s"] > 0
    assert out["matmul_peak_gflops_per_s"] > 0 and out["matmul_shape"]
    assert out["gflops_per_s"] == pytest.approx(
        out["flops_per_step"] * out["jax_steps_per_s"] / 1e9
    )


def test_dgcnn_smoke_json_without_torch(monkeypatch, capsys):
    """``--model dgcnn`` needs no PyTorch (here without the PointNet reference: see below) and
    times the step training runs: ``occjax.train.make_train_step`` of occjax.models' DGCNN."""
    monkeypatch.setattr(bench, "torch_available", lambda: False)
    built, stepped = [], []
    make_model, make_train_step = models.make_model, occ_train.make_train_step

    def spy_model(*a, **k):
        built.append(make_model(*a, **k))
        return built[-1]

    def spy_step(*a, **k):
        stepped.append(a[0])
        return make_train_step(*a, **k)

    monkeypatch.setattr(models, "make_model", spy_model)
    monkeypatch.setattr(occ_train, "make_train_step", spy_step)
    argv = "--json --model dgcnn --k 4 --width 0.125 --batch 4 --points 16 --steps 1"
    argv += " --repeats 1 --warmup 0 --input-dim 4 --no-pipeline --no-reference"
    assert bench.main(argv.split()) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["model"], out["k"], out["batch"], out["points"]) == ("dgcnn", 4, 4, 16)
    assert out["jax_samples_per_s"] > 0 and out["jax_infer_samples_per_s"] > 0
    assert "cost_vs_pointnet" not in out
    assert all(np.isfinite(v) for v in out["final_loss"].values())
    _check_cost_fields(out)
    from occjax.models.dgcnn import DGCNN

    assert [type(m) for m in built] == [DGCNN] and built[0].k == 4 and len(stepped) == 1
    assert out["num_params"] == sum(
        x.size for x in jax.tree.leaves(nnx.state(built[0], nnx.Param))
    )


def test_time_interleaved_alternates_the_order_and_warms_every_block():
    calls = []

    class Recorder:
        def __init__(self, name):
            self.name = name

        def train(self, steps):
            calls.append((self.name, "train", steps))

        def infer(self, steps):
            calls.append((self.name, "infer", steps))

    runners = {"a": Recorder("a"), "b": Recorder("b")}
    rates, load = train_steps.time_interleaved(
        runners, repeats=2, warmup=1, steps=3, infer_steps=5
    )
    block = [("train", 1), ("train", 3), ("infer", 1), ("infer", 5)]
    expected = [(n, *m) for order in ("ab", "ba") for n in order for m in block]
    assert calls == expected
    assert sorted(rates) == ["a_infer", "a_train", "b_infer", "b_train"]
    assert all(len(v) == 2 and min(v) > 0 for v in rates.values()) and len(load) == 3


def test_dgcnn_against_the_pointnet_reference(monkeypatch):
    """The reference is timed in the same interleaved blocks; cost = time per sample ratio.
    (Stub runners: the real ones are compiled by the smoke tests.)"""

    class Stub:
        num_params, last_loss, device = 10, 1.0, "cpu"

        def __init__(self, seconds_per_step):
            self.dt = seconds_per_step

        def train(self, steps):
            time.sleep(self.dt * steps)

        infer = train

        def cost(self):
            return {"flops": 1e6, "matmul": None}

    seconds = {"dgcnn": 0.02, "pointnet": 0.005}
    monkeypatch.setattr(train_dgcnn, "JaxRunner", lambda *a, model: Stub(seconds[model]))
    args = bench.parse_args("--model dgcnn --batch 2 --steps 2 --repeats 2 --no-pipeline".split())
    out = bench.run(args)
    assert out["cost_vs_pointnet"] == pytest.approx(
        out["pointnet_samples_per_s"] / out["jax_samples_per_s"]
    )
    assert 2.0 < out["cost_vs_pointnet"] < 4.5  # 4x, give or take sleep jitter
    assert out["gflops_per_s"] == pytest.approx(1e-3 * out["jax_steps_per_s"])
    assert np.isnan(out["matmul_peak_gflops_per_s"]) and out["matmul_shape"] is None


@needs_torch
def test_smoke_json(capsys):
    argv = [
        "--json",
        "--width",
        "0.125",
        "--batch",
        "4",
        "--points",
        "32",
        "--steps",
        "1",
        "--repeats",
        "1",
        "--warmup",
        "0",
        "--torch-impl",
        "both",
        "--input-dim",
        "3",
    ]
    assert bench.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "jax_samples_per_s",
        "torch_samples_per_s",
        "ratio",
        "batch",
        "points",
        "input_dim",
        "device",
        "jax_infer_samples_per_s",
        "torch_infer_samples_per_s",
        "infer_ratio",
        "preset",
        "threads",
        "pipeline_samples_per_s",
        "gflops_per_s",
        "matmul_peak_gflops_per_s",
    ):
        assert key in out, key
    assert out["model"] == "pointnet"
    _check_cost_fields(out)
    assert (out["batch"], out["points"], out["input_dim"]) == (4, 32, 3)
    assert out["jax_samples_per_s"] > 0 and out["torch_samples_per_s"] > 0
    assert out["ratio"] == pytest.approx(out["jax_samples_per_s"] / out["torch_samples_per_s"])
    assert set(out["per_impl"]) == {"linear", "conv1d"}
    assert all(np.isfinite(v) for v in out["final_loss"].values())


@needs_torch
@pytest.mark.parametrize("d,c,width", [(4, 7, 1.0), (3, 5, 0.25)])
def test_torch_twin_parameter_count(d, c, width):
    jax_model = PointNet(d, c, width=width, rngs=nnx.Rngs(0))
    n_jax = sum(x.size for x in jax.tree.leaves(nnx.state(jax_model, nnx.Param)))
    for impl in ("linear", "conv1d"):
        torch_model = torch_pointnet.make_torch_pointnet(d, c, width=width, impl=impl)
        assert torch_pointnet.torch_param_count(torch_model) == n_jax


@needs_torch
@pytest.mark.parametrize("impl", ["linear", "conv1d"])
def test_torch_twin_computes_the_same_function(impl):
    """Same weights -> same logits, transforms, batch statistics and gradients."""
    import torch

    d, c, width = 4, 5, 0.25
    jax_model = PointNet(d, c, width=width, dropout_rate=0.0, rngs=nnx.Rngs(3))
    # Non-trivial T-Nets: perturb the zero-initialised output kernels.
    for tnet in (jax_model.input_tnet, jax_model.feature_tnet):
        k = tnet.out.kernel
        k[...] = 0.01 * jax.random.normal(jax.random.key(7), k.shape)
    torch_model = torch_pointnet.make_torch_pointnet(d, c, width=width, dropout_rate=0.0, impl=impl)
    assert torch_pointnet.copy_jax_to_torch(jax_model, torch_model) == len(
        jax.tree.leaves(nnx.state(jax_model, (nnx.Param, nnx.BatchStat)))
    )
    pts = np.random.default_rng(0).normal(size=(6, 40, d)).astype(np.float32)
    mask = jnp.ones((6, 40), bool)

    def compare(a, b, tol=2e-4):
        np.testing.assert_allclose(np.asarray(a), b.detach().numpy(), rtol=tol, atol=tol)

    # eval mode
    jax_model.eval()
    torch_model.eval()
    jl, jt = jax_model(jnp.asarray(pts), mask)
    tl, tt = torch_model(torch.from_numpy(pts))
    compare(jl, tl)
    compare(jt, tt)

    # train mode: logits, loss gradients and updated running statistics
    jax_model.train()
    torch_model.train()
    labels = np.arange(6) % c
    graphdef, params, rest = nnx.split(jax_model, nnx.Param, ...)

    def loss_fn(params):
        m = nnx.merge(graphdef, params, rest, copy=True)
        logits, t = m(jnp.asarray(pts), mask)
        ce = jnp.mean(-jax.nn.log_softmax(logits)[jnp.arange(6), labels])
        return ce + feature_transform_regularizer(t), (logits, nnx.state(m, nnx.BatchStat))

    (jloss, (jl, jstats)), jgrads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params)
    tl, tt = torch_model(torch.from_numpy(pts))
    tloss = torch.nn.functional.cross_entropy(
        tl, torch.from_numpy(labels)
    ) + torch_pointnet.torch_regularizer(tt)
    tloss.backward()
    compare(jl, tl, tol=1e-3)
    assert float(jloss) == pytest.approx(float(tloss.detach()), rel=1e-4)
    tparams = dict(torch_model.named_parameters())
    # last classifier layer and the first shared-MLP layer of the input T-Net
    g = jgrads["classifier"]["kernel"][...]
    compare(g, tparams["classifier.weight"].grad.T, tol=1e-3)
    g = jgrads["input_tnet"]["mlp"]["linears"][0]["kernel"][...]
    tg = tparams["input_tnet.mlp.linears.0.weight"].grad.reshape(g.shape[1], g.shape[0]).T
    np.testing.assert_allclose(np.asarray(g), tg.numpy(), rtol=2e-2, atol=2e-3 * np.abs(g).max())
    bufs = dict(torch_model.named_buffers())
    compare(jstats["mlp2"]["norms"][1]["mean"][...], bufs["mlp2.norms.1.running_mean"])
    # Flax stores the biased batch variance in its running average; PyTorch the unbiased one.
    n = 6 * 40
    jvar = jstats["mlp2"]["norms"][1]["var"][...]
    tvar = bufs["mlp2.norms.1.running_var"].numpy()
    np.testing.assert_allclose(
        (np.asarray(jvar) - 0.9) * n / (n - 1), tvar - 0.9, rtol=1e-3, atol=1e-5
    )


def test_cost_counts_a_loop_of_blocks_with_its_count_context():
    """XLA counts a loop's body once: a product in 4 blocks of a lax.map counts as one block;
    traced again inside count_context (one block, the same arithmetic) it counts in full."""
    import contextlib

    blocks = {"n": 4}

    @contextlib.contextmanager
    def one_block():
        blocks["n"] = 1
        try:
            yield
        finally:
            blocks["n"] = 4

    def f(a, b):
        n = blocks["n"]
        return jax.lax.map(lambda x: x @ b, a.reshape(n, -1, a.shape[1])).reshape(-1, b.shape[1])

    a, b = jnp.ones((64, 32)), jnp.ones((32, 48))
    full = 2 * 64 * 48 * 32
    plain = flops.step_cost(jax.jit(f), a, b)
    assert plain["flops"] < 0.5 * full  # the body (16 rows) once
    _, counted = flops.compile_with_cost(jax.jit(f), a, b, count_context=one_block)
    assert counted["flops"] >= full and counted["flops"] < 1.1 * full
    assert counted["flops_compiled"] == pytest.approx(plain["flops"])
    assert counted["matmul"]["lhs"] == (64, 32) and blocks["n"] == 4


def test_profile_classifies_ops_by_their_named_scopes():
    from occjax.bench.train_profile import classify

    assert classify("jit(train_step)/transpose(jvp(mlp2))/pooled_layer/while") == (
        "mlp2",
        "pooled_layer",
        "backward",
    )
    assert classify("jit(train_step)/jvp(input_tnet)/batch_norm/mul") == (
        "input_tnet",
        "batch_norm",
        "forward",
    )
    assert classify("jit(train_step)/jvp(feature_tnet)/dot_general") == (
        "feature_tnet",
        "layers",
        "forward",
    )
    assert classify("jit(train_step)/optimizer/add") == ("optimizer", "", "")
    assert classify("jit(train_step)/augment/jit(_normal)/erf_inv") == ("augment", "", "")
    assert classify("jit(train_step)/transpose(jvp(head))/dot_general") == (
        "head",
        "",
        "backward",
    )
    assert classify("jit(train_step)/add") == ("other", "", "")


def test_profile_smoke_json(capsys):
    """--profile: no PyTorch needed; every part of the step is found and the parts add up."""
    argv = ["--profile", "--json", "--width", "0.125", "--batch", "4", "--points", "32"]
    assert bench.main(argv + ["--steps", "2", "--warmup", "0"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "profile" and out["step_ms"] > 0
    assert sum(r["share"] for r in out["parts"]) == pytest.approx(1.0)
    assert sum(r["ms_per_step"] for r in out["parts"]) == pytest.approx(out["step_ms"])
    found = {r["part"] for r in out["parts"]}
    for part in ("input_tnet", "mlp1", "feature_tnet", "mlp2", "head", "optimizer", "augment"):
        assert part in found, (part, found)
    pooled = {(r["part"], r["pass"]) for r in out["parts"] if r["subpart"] == "pooled_layer"}
    assert ("mlp2", "forward") in pooled and ("mlp2", "backward") in pooled
    assert out["top_ops"] and out["top_ops"][0]["share"] > 0
