"""Baseline learners and the factory: A-GEM projection and quotas, DER's stored logits, replay
mechanics, factory errors, and that no learner ever sees a task id."""
from __future__ import annotations

import copy

import pytest
import torch
from torch import Tensor, nn

from h2c.grads import flat_grad
from h2c.interface import Batch, concat
from h2c.loss import LOGITS_INIT
from tiny_pipeline import tiny_settings
from pipeline.train.learners import make_learner, methods
from pipeline.train.learners.agem import AGEM, project
from pipeline.train.learners.der import DER

N_IN, OUT = 6, (3, 4)


class TinyModel(nn.Module):
    """A linear map from ``batch['x']`` to ``[N, 3, 4]`` logits (vmap-friendly)."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(N_IN, OUT[0] * OUT[1])

    def forward(self, batch: Batch) -> Tensor:
        return self.fc(batch["x"]).reshape(-1, *OUT)


def tiny_loss(logits: Tensor, batch: Batch) -> Tensor:
    return (logits - batch["y"][:, None, None]).square().mean(dim=(1, 2))


def make_batch(n: int, start: int, sign: float = 1.0, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed + start)
    return {
        "x": torch.rand(n, N_IN, generator=g),
        "y": sign * torch.ones(n),
        "sample_id": torch.arange(start, start + n, dtype=torch.long),
    }


METHODS = list(methods())
WITH_MEMORY = [m for m in METHODS if methods()[m].memory]


def build(method: str, buffer_size: int = 16, seed: int = 0, lr: float = 1e-2, **settings: float):
    """``method``'s learner on :class:`TinyModel`; ``settings`` replace the tiny defaults of those it declares."""
    torch.manual_seed(seed)
    return make_learner(method, TinyModel(), tiny_loss, lr=lr, generator=torch.Generator().manual_seed(seed),
                        buffer_size=buffer_size, settings=tiny_settings(method, **({"replay_batch": 4, "compare": 4} | settings)))


# -- factory ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_reports_memory(method: str) -> None:
    learner = build(method)
    for step in range(6):
        loss = learner.observe(make_batch(4, 4 * step))
        assert isinstance(loss, float) and loss == loss
    learner.end_task(make_batch(20, 100))
    ids = learner.memory_sample_ids()
    assert ids.dtype == torch.long
    if not methods()[method].memory:
        assert ids.numel() == 0
    else:
        assert 0 < ids.numel() <= 16
        assert set(ids.tolist()) <= set(range(24)) | set(range(100, 120))


def test_unknown_method_lists_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown method 'ewcc' \(did you mean 'ewc'\?\); known methods: agem.*h2c_cp_only"):
        make_learner("ewcc", TinyModel(), tiny_loss, lr=0.1, generator=torch.Generator(), buffer_size=4, settings={})


@pytest.mark.parametrize("method", WITH_MEMORY)
def test_zero_buffer_is_an_error_for_replay_methods(method: str) -> None:
    with pytest.raises(ValueError, match=rf"{method}.*buffer_size.*0"):
        build(method, buffer_size=0)


@pytest.mark.parametrize("method", [m for m in METHODS if m not in WITH_MEMORY])
def test_zero_buffer_is_fine_for_memory_free_methods(method: str) -> None:
    build(method, buffer_size=0).observe(make_batch(4, 0))


def test_settings_other_than_the_declared_ones_are_errors() -> None:
    args = {"lr": 0.1, "generator": torch.Generator(), "buffer_size": 4}
    with pytest.raises(ValueError, match=r"method 'der': missing key 'methods.der.replay_batch'"):
        make_learner("der", TinyModel(), tiny_loss, settings={"alpha": 1.0}, **args)
    with pytest.raises(ValueError, match=r"method 'der': unknown key methods.der.replay \(did you mean "
                                         r"methods.der.replay_batch\?\); methods.der takes: alpha, replay_batch"):
        make_learner("der", TinyModel(), tiny_loss, settings={"alpha": 1.0, "replay_batch": 8, "replay": 8}, **args)
    with pytest.raises(ValueError, match=r"method 'ewc': methods.ewc.gamma is 1.5; expected a number >= 0 and <= 1"):
        make_learner("ewc", TinyModel(), tiny_loss, settings={"penalty": 1.0, "gamma": 1.5}, **args)


@pytest.mark.parametrize("key", ["replay_batch", "compare"])
def test_non_positive_replay_settings_are_errors(key: str) -> None:
    with pytest.raises(ValueError, match=key):
        build("gss", **{key: 0})


@pytest.mark.parametrize("method", METHODS)
def test_learners_only_see_the_batch_keys(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Everything that reaches the model or the loss carries the run's batch keys (+ memory extras), never a task id."""
    seen: set[str] = set()
    original = TinyModel.forward

    def spy(self: TinyModel, batch: Batch) -> Tensor:
        seen.update(batch)
        return original(self, batch)

    monkeypatch.setattr(TinyModel, "forward", spy)
    learner = build(method)
    for step in range(5):
        learner.observe(make_batch(4, 4 * step))
    learner.end_task(make_batch(8, 50))
    learner.observe(make_batch(4, 60))
    assert seen <= {"x", "y", "sample_id", LOGITS_INIT, "replay_weight"}
    assert not any("task" in k for k in seen)


def test_state_dict_round_trip_gives_identical_continuation() -> None:
    for method in ("der", "agem", "gss", "h2c", "ewc", "lwf"):
        a = build(method, seed=3)
        for step in range(5):
            a.observe(make_batch(4, 4 * step))
        a.end_task(make_batch(8, 40))
        b = build(method, seed=99)
        b.load_state_dict(copy.deepcopy(a.state_dict()))
        for step in range(5, 8):
            assert a.observe(make_batch(4, 4 * step)) == b.observe(make_batch(4, 4 * step))
        assert torch.equal(a.memory_sample_ids(), b.memory_sample_ids())


# -- ER / DER / DER++ -------------------------------------------------------------------------------
def test_der_stores_logits_at_insertion_time() -> None:
    learner = build("der", buffer_size=100)
    assert isinstance(learner, DER)
    batches = [make_batch(4, 4 * step) for step in range(5)]
    expected = []
    for batch in batches:
        with torch.no_grad():
            expected.append(learner.model(batch))  # the parameters before this step's update
        learner.observe(batch)
    memory = learner.memory.get(torch.arange(20))
    assert torch.equal(memory["sample_id"], torch.arange(20))
    torch.testing.assert_close(memory[LOGITS_INIT], torch.cat(expected))
    with torch.no_grad():  # and they are not the current model's logits
        assert not torch.allclose(memory[LOGITS_INIT], learner.model(memory))


def test_der_loss_is_task_loss_plus_alpha_mse_in_one_forward(monkeypatch: pytest.MonkeyPatch) -> None:
    learner = build("der", alpha=0.5)
    for step in range(4):
        learner.observe(make_batch(4, 4 * step))
    calls: list[int] = []
    original = TinyModel.forward
    monkeypatch.setattr(TinyModel, "forward", lambda self, b: calls.append(len(b["x"])) or original(self, b))
    batch = make_batch(4, 80)
    state = learner.generator.get_state()
    replay = learner.memory.sample(4)
    learner.generator.set_state(state)
    with torch.no_grad():
        logits_new, logits_replay = original(learner.model, batch), original(learner.model, replay)
    expected = tiny_loss(logits_new, batch).mean() + 0.5 * (logits_replay - replay[LOGITS_INIT]).square().mean()
    assert learner.observe(batch) == pytest.approx(float(expected), rel=1e-6)
    assert calls == [8]  # one forward over concat(new, replay)


def test_derpp_and_er_replay_into_one_forward(monkeypatch: pytest.MonkeyPatch) -> None:
    for method, rows in (("er", 8), ("derpp", 12)):
        learner = build(method)
        for step in range(4):
            learner.observe(make_batch(4, 4 * step))
        calls: list[int] = []
        original = TinyModel.forward
        monkeypatch.setattr(TinyModel, "forward", lambda self, b: calls.append(len(b["x"])) or original(self, b))
        learner.observe(make_batch(4, 80))
        monkeypatch.setattr(TinyModel, "forward", original)
        assert calls == [rows]


# -- A-GEM ------------------------------------------------------------------------------------------
def test_project_removes_the_conflict() -> None:
    g, g_ref = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([-1.0, 1.0, 0.0])
    assert torch.dot(g, g_ref) < 0
    projected = project(g, g_ref)
    assert torch.dot(projected, g_ref) == pytest.approx(0.0, abs=1e-6)
    torch.testing.assert_close(projected, g - torch.dot(g, g_ref) / torch.dot(g_ref, g_ref) * g_ref)


def test_project_keeps_agreeing_and_zero_reference_gradients() -> None:
    g = torch.tensor([1.0, 2.0])
    assert torch.equal(project(g, torch.tensor([1.0, 0.0])), g)
    assert torch.equal(project(g, torch.zeros(2)), g)


def test_agem_step_gradient_does_not_conflict_with_memory() -> None:
    learner = build("agem", buffer_size=8, lr=0.1)
    assert isinstance(learner, AGEM)
    learner.end_task(make_batch(8, 0, sign=-1.0))  # memory wants y = -1 ...
    batch = make_batch(4, 100, sign=1.0)  # ... the new task y = +1: conflicting gradients
    before = copy.deepcopy(learner.model)
    state = learner.generator.get_state()
    learner.observe(batch)
    learner.generator.set_state(state)
    memory = learner.memory.sample(learner.replay_batch)  # the same reference sample as the step
    tiny_loss(before(memory), memory).mean().backward()
    g_ref = flat_grad(before)
    before.zero_grad()
    tiny_loss(before(batch), batch).mean().backward()
    g = flat_grad(before)
    applied = flat_grad(learner.model)  # what the Adam step used
    assert torch.dot(g, g_ref) < 0
    assert torch.dot(applied, g_ref) >= -1e-6 * g_ref.norm() * applied.norm()
    torch.testing.assert_close(applied, project(g, g_ref))


def test_agem_quota_is_split_over_tasks_seen() -> None:
    learner = build("agem", buffer_size=10)
    assert learner.memory_sample_ids().numel() == 0  # nothing before the first boundary
    learner.observe(make_batch(4, 0))
    tasks = [make_batch(30, 1000 * (t + 1)) for t in range(4)]
    for t, data in enumerate(tasks):
        learner.end_task(data)
        quota = 10 // (t + 1)
        task_of = learner.memory_sample_ids() // 1000 - 1
        counts = torch.bincount(task_of, minlength=4).tolist()
        assert counts == [quota] * (t + 1) + [0] * (3 - t)
        assert learner.task_counts == [quota] * (t + 1)
    # Eviction keeps earlier samples: task 1's survivors are a subset of what it held before.
    held = set(learner.memory_sample_ids().tolist())
    assert len(held) == 8 and held <= {int(i) for d in tasks for i in d["sample_id"]}


def test_agem_small_task_takes_what_it_has() -> None:
    learner = build("agem", buffer_size=10)
    learner.end_task(make_batch(3, 1000))
    learner.end_task(make_batch(30, 2000))
    assert learner.task_counts == [3, 5]
    assert learner.memory_sample_ids().numel() == 8


# -- GSS --------------------------------------------------------------------------------------------
def test_gss_fills_then_selects_with_the_separation_rule() -> None:
    learner = build("gss", buffer_size=8)
    for step in range(2):
        learner.observe(make_batch(4, 4 * step))
    assert learner.memory_sample_ids().tolist() == list(range(8))
    for step in range(2, 12):
        learner.observe(make_batch(4, 4 * step))
    assert len(learner.memory) == 8
    assert ((learner.memory.scores >= 0) & (learner.memory.scores <= 2)).all()


def test_gss_step_is_mean_task_loss_over_new_and_replay() -> None:
    learner = build("gss", buffer_size=8)
    for step in range(2):
        learner.observe(make_batch(4, 4 * step))
    reference = copy.deepcopy(learner.model)
    state = learner.generator.get_state()
    slots = learner.memory.random_slots(4)
    learner.generator.set_state(state)
    batch = make_batch(4, 80)
    full = concat(batch, learner.memory.get(slots), keys=list(batch))
    tiny_loss(reference(full), full).mean().backward()
    learner.observe(batch)
    torch.testing.assert_close(flat_grad(learner.model), flat_grad(reference))
