"""The training step that never waits for the device: queued steps (``submit``/``flush``) equal
synced ones bitwise, the whole step equals a plain reference step (per-field host checks, plain
Adam) within float32 rounding, a bad batch is caught with one host read and never trained on
(nor is anything queued after it, when it stops training), and the compiled / CUDA-graphed
variants compute the same step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from dpm_core.nn.loss import mulaw, tonemapped_loss
from dpm_core.nn.models import build_model, preset
from dpm_core.nn.train import BadBatchError, Trainer, TrainConfig, predict

from test_train import caustic_batch  # noqa: E402  (tests/nn is on sys.path)


@pytest.fixture(scope="module")
def batches():
    rng = np.random.default_rng(1)
    return [caustic_batch(rng, B=32, K=16) for _ in range(4)]


def new_trainer(arch="dpm", seed=0, device="cpu", **kw):
    torch.manual_seed(seed)
    kw.setdefault("lr", 1e-3)
    return Trainer(build_model(preset(arch, preprocessing="test")).to(device), TrainConfig(**kw), device)


def params(tr):
    return [p.detach().clone() for p in tr.model.parameters()]


def with_nan(b, field="flux"):
    x = getattr(b, field).clone()
    x.view(-1)[3] = float("nan")
    return dataclasses.replace(b, **{field: x})


class HostReads(TorchDispatchMode):
    """Counts the reads of tensor values into Python (``.item()``, ``bool()``, ``float()``,
    ``.tolist()``): on CUDA each is a host-device sync."""

    def __enter__(self):
        self.n, self._tolist = 0, torch.Tensor.tolist
        mode = self

        def tolist(t):
            mode.n += 1
            return mode._tolist(t)

        torch.Tensor.tolist = tolist
        return super().__enter__()

    def __exit__(self, *exc):
        torch.Tensor.tolist = self._tolist
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket.__name__ == "_local_scalar_dense":
            self.n += 1
        return func(*args, **(kwargs or {}))


def reference_losses(batches, steps, lr=1e-3, seed=0):
    """The step written plainly: per-field host checks, a host read of the loss, plain Adam."""
    torch.manual_seed(seed)
    model = build_model(preset("dpm", preprocessing="test"))
    opt = torch.optim.Adam(model.parameters(), lr=lr, foreach=False, fused=False)
    out = []
    for i in range(steps):
        b = batches[i % len(batches)]
        assert all(bool(torch.isfinite(getattr(b, f)).all()) for f in ("features", "flux", "gt", "weight"))
        _, t = predict(model, b)
        loss = tonemapped_loss(t, mulaw(b.gt), b.weight, "l2")
        out.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return out, [p.detach() for p in model.parameters()]


def test_the_step_equals_a_plain_reference_step(batches):
    """Fused Adam and the device-side guard change nothing but float32 rounding."""
    tr = new_trainer()
    start = params(tr)
    got = [tr.train_step(batches[i % 4]) for i in range(10)]
    ref, ref_params = reference_losses(batches, 10)
    np.testing.assert_allclose(got, ref, rtol=2e-5)
    moved = max(float((a - b).abs().max()) for a, b in zip(params(tr), start))
    off = max(float((a - b).abs().max()) for a, b in zip(params(tr), ref_params))
    assert moved > 5e-3 and off < 1e-3 * moved, (moved, off)  # Adam moved ~lr a step, the same way


def test_queued_steps_equal_synced_steps_bitwise(batches):
    synced, queued = new_trainer(), new_trainer()
    ref = [synced.train_step(batches[i % 4]) for i in range(7)]
    for i in range(7):
        queued.submit(batches[i % 4])
    assert queued.step == 7
    assert queued.flush() == ref and queued.flush() == []
    assert all(torch.equal(a, b) for a, b in zip(params(synced), params(queued)))


def test_a_queued_run_makes_one_host_read(batches):
    tr = new_trainer()
    tr.train_step(batches[0])  # lazy optimizer state
    with HostReads() as reads:
        for i in range(6):
            tr.submit(batches[i % 4])
    assert reads.n == 0
    with HostReads() as reads:
        assert len(tr.flush()) == 6
    assert reads.n == 1
    with HostReads() as reads:  # the synced step: one read, not one per input field
        tr.train_step(batches[1])
    assert reads.n == 1


def test_a_bad_batch_is_caught_with_one_read_and_stops_everything_after_it(batches):
    """on_bad_batch=error: the flush that finds it raises, naming where and the step; the weights
    are those after the last good step (the bad batch and those queued after it were not applied);
    the trainer then goes on as one that never saw them."""
    tr, ref = new_trainer(), new_trainer()
    ref_losses = [ref.train_step(batches[i]) for i in range(2)]
    after_two = params(ref)
    for i in range(2):
        tr.submit(batches[i], where=f"b{i}")
    tr.submit(with_nan(batches[2], "gt"), where="part-3 row 7")
    tr.submit(batches[3], where="b3")  # queued after it: must not be applied either
    with HostReads() as reads, pytest.raises(BadBatchError, match=r"part-3 row 7: step 3: gt: NaN or inf in the input"):
        tr.flush()
    assert reads.n == 1
    assert tr.step == 2 and tr.skipped == 0
    assert all(torch.equal(a, b) for a, b in zip(after_two, params(tr)))
    assert tr.flush() == ref_losses  # the steps before it are still reported (once)
    assert tr.flush() == []
    # it goes on from there: the same losses as the trainer that never saw the bad batch
    assert tr.train_step(batches[3]) == ref.train_step(batches[3])


def test_skip_mode_leaves_out_only_the_bad_batch(batches):
    tr, ref = new_trainer(on_bad_batch="skip"), new_trainer()
    good = [batches[0], batches[1], batches[2], batches[3]]
    for b in good[:2] + [with_nan(batches[0], "features")] + good[2:]:
        tr.submit(b)
    assert tr.step == 5
    got = tr.flush()
    assert tr.step == 4 and tr.skipped == 1
    assert got == [ref.train_step(b) for b in good]  # bitwise: the bad one changed nothing
    assert all(torch.equal(a, b) for a, b in zip(params(ref), params(tr)))


def test_nan_in_a_padded_photon_is_not_an_error(batches):
    b = batches[0]
    mask, feats = b.mask.clone(), b.features.clone()
    mask[:, -1] = False
    feats[:, -1] = float("nan")
    tr = new_trainer()
    tr.submit(dataclasses.replace(b, mask=mask, features=feats))
    assert all(math.isfinite(v) for v in tr.flush())


def test_a_diverged_network_stops_training_in_either_mode(batches):
    """Finite inputs, non-finite loss: BadBatchError naming the loss, and no update."""
    for mode in ("error", "skip"):
        tr = new_trainer(on_bad_batch=mode)
        tr.train_step(batches[0])
        with torch.no_grad():
            tr.model.predictor[-1].bias.fill_(float("inf"))
        before = params(tr)
        tr.submit(batches[1], where="here")
        tr.submit(batches[2])
        with pytest.raises(BadBatchError, match=r"here: step 2: loss: (inf|nan) from finite inputs"):
            tr.flush()
        assert tr.step == 1
        assert all(torch.equal(a, b) for a, b in zip(before, params(tr)))


def test_resume_from_a_plain_adam_state_keeps_the_fused_step(batches):
    """A training state saved by another Adam implementation (an older run) loads: the trainer
    keeps its own fused update and continues the same curve (up to Adam's rounding)."""
    old = new_trainer()
    old.opt = torch.optim.Adam(old.model.parameters(), lr=1e-3, foreach=False)
    for i in range(3):
        old.train_step(batches[i])
    state = old.state_dict()
    weights = {k: v.clone() for k, v in old.model.state_dict().items()}
    new = new_trainer(seed=5)
    new.model.load_state_dict(weights)
    new.load_state_dict(state)
    assert new.opt.param_groups[0]["fused"] and new.step == 3
    a, b = old.train_step(batches[3]), new.train_step(batches[3])
    assert a == pytest.approx(b, rel=1e-5)


def test_validation_skips_a_bad_batch_and_counts_it(batches):
    tr = new_trainer()
    good = tr.evaluate(batches[:2])
    assert tr.evaluate([batches[0], with_nan(batches[2], "weight"), batches[1]]) == good
    assert tr.skipped == 1


@pytest.mark.slow
def test_compiled_step_matches_eager(batches):
    """torch.compile of the forward pass and loss (Inductor, ~20 s on the CPU): the same losses
    within float32 rounding, and a bad batch is still caught."""
    eager, comp = new_trainer(), new_trainer(compile=True)
    ref = [eager.train_step(batches[i % 4]) for i in range(6)]
    got = [comp.train_step(batches[i % 4]) for i in range(6)]
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    comp.submit(with_nan(batches[0], "radius"))
    with pytest.raises(BadBatchError, match="radius: NaN or inf"):
        comp.flush()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("mode", ["error", "skip"])
def test_graphed_step_matches_eager_on_cuda(batches, mode):
    """The captured step replays the eager step's kernels: the same losses (float32, no autocast),
    no host read per step, a bad batch caught and not trained on, a second K gets its own graph."""
    cuda = [b.to("cuda") for b in batches]
    eager = new_trainer(device="cuda", cuda_graphs=False, on_bad_batch=mode)
    graphed = new_trainer(device="cuda", cuda_graphs=True, on_bad_batch=mode)
    ref = [eager.train_step(cuda[i % 4]) for i in range(6)]
    for i in range(6):
        graphed.submit(cuda[i % 4])
    np.testing.assert_allclose(graphed.flush(), ref, rtol=1e-6)
    assert graphed.graphs == 1
    before = params(graphed)
    graphed.submit(with_nan(cuda[0], "n_emitted"))
    if mode == "error":
        with pytest.raises(BadBatchError, match="n_emitted: NaN or inf"):
            graphed.flush()
    else:
        assert graphed.flush() == [] and graphed.skipped == 1
    assert graphed.step == 6
    assert all(torch.equal(a, b) for a, b in zip(before, params(graphed)))
    assert graphed.train_step(cuda[1]) == pytest.approx(eager.train_step(cuda[1]), rel=1e-6)
    small = [dataclasses.replace(b, **{f: getattr(b, f)[:, :8] for f in ("features", "flux", "mask")}, k=8)
             for b in cuda[:2]]
    assert math.isfinite(graphed.train_step(small[0])) and graphed.graphs == 2


def test_train_step_after_many_queued_steps(batches, monkeypatch):
    """submit syncs by itself every MAX_PENDING steps; train_step still returns its own loss."""
    import dpm_core.nn.train as train

    monkeypatch.setattr(train, "MAX_PENDING", 3)
    tr, ref = new_trainer(), new_trainer()
    want = [ref.train_step(batches[i % 4]) for i in range(6)]
    tr.submit(batches[0])
    tr.submit(batches[1])
    assert tr.train_step(batches[2]) == want[2]  # the third: synced inside submit
    tr.submit(batches[3])
    assert tr.train_step(batches[0]) == want[4]
    assert tr.flush() == want[:2] + [want[3]]
