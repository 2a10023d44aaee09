"""Buffers: reservoir uniformity, separation-buffer admission rule and probabilities, state."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from h2c.buffers import CompletionBuffer, ReservoirBuffer, SeparationBuffer, separation_scores


def stream(start: int, n: int) -> dict[str, torch.Tensor]:
    ids = torch.arange(start, start + n)
    return {"sample_id": ids, "target": torch.stack([ids * 0.25, ids * -0.5], 1).float()}


def test_completion_buffer_is_reservoir() -> None:
    assert CompletionBuffer is ReservoirBuffer


def test_reservoir_fills_in_order_then_keeps_capacity() -> None:
    buf = ReservoirBuffer(5, torch.Generator().manual_seed(0))
    buf.add(stream(0, 3))
    assert buf.data["sample_id"][:3].tolist() == [0, 1, 2] and len(buf) == 3
    buf.add(stream(3, 9))
    assert len(buf) == 5 and buf.seen == 12
    assert buf.data["target"].dtype == torch.float32  # float labels kept, not rounded
    held = buf.data["sample_id"].tolist()
    assert len(set(held)) == 5
    assert torch.equal(buf.data["target"][:, 0], buf.data["sample_id"] * 0.25)


def test_reservoir_sampling_is_uniform() -> None:
    """After a stream of 20 (batches of 4 cross the capacity 6), each position is held w.p. 6/20."""
    from scipy.stats import chisquare  # here: scipy.stats takes 1.4 s to import in every test worker
    gen = torch.Generator().manual_seed(1234)
    length, capacity, streams = 20, 6, 1000
    counts = np.zeros(length)
    for _ in range(streams):
        buf = ReservoirBuffer(capacity, gen)
        for start in range(0, length, 4):
            buf.add(stream(start, 4))
        counts[buf.data["sample_id"].numpy()] += 1
    assert counts.sum() == streams * capacity
    assert chisquare(counts).pvalue > 1e-3


def test_separation_scores_use_max_cosine_over_all_compared() -> None:
    mem = torch.eye(8, 5 + 8)[:, 5:] * 3.0  # 8 orthogonal memory gradients (P = 8)
    new = torch.stack([mem[7] * 0.1, -mem[2], torch.tensor([1.0, 1.0] + [0.0] * 6)])
    q = separation_scores(new, mem)
    # matches only the 8th compared sample -> 2; opposite to one, orthogonal to the others -> 1 (max);
    # 45 degrees to the first two -> 1 + cos(45)
    assert torch.allclose(q, torch.tensor([2.0, 1.0, 1.0 + 2**-0.5]))
    assert torch.allclose(separation_scores(-torch.ones(1, 8), torch.ones(3, 8)), torch.zeros(1), atol=1e-6)
    assert torch.equal(separation_scores(new, mem[:0]), torch.full((3,), 0.1))  # Algorithm 1's first score


def full_buffer(scores: list[float], seed: int = 0) -> SeparationBuffer:
    buf = SeparationBuffer(len(scores), torch.Generator().manual_seed(seed), compare=8)
    buf.add(stream(0, len(scores)), torch.tensor(scores))
    assert torch.equal(buf.scores, torch.tensor(scores))
    return buf


def test_separation_fills_while_not_full_whatever_the_score() -> None:
    buf = SeparationBuffer(4, torch.Generator().manual_seed(0))
    written = buf.add(stream(0, 3), torch.tensor([2.0, 2.0, 0.5]))
    assert written.tolist() == [0, 1, 2] and len(buf) == 3
    # the batch crosses the capacity: one fill, then q = 2 samples are never admitted
    written = buf.add(stream(3, 3), torch.tensor([2.0, 2.0, 1.0]))
    assert written.tolist() == [3, -1, -1]
    assert buf.data["sample_id"].tolist() == [0, 1, 2, 3] and buf.seen == 6


def test_separation_never_admits_a_gradient_matching_memory() -> None:
    gen = torch.Generator().manual_seed(5)
    mem_grads = torch.randn(6, 20, generator=gen)
    buf = full_buffer([0.1, 0.3, 0.5, 0.7, 0.9, 0.2])
    before = {k: v.clone() for k, v in buf.data.items()}
    for step in range(50):
        compared = buf.draw(0)[0]  # replay nothing: the B compared slots
        new_grads = mem_grads[compared[torch.arange(4) % len(compared)]] * (1 + step)  # same direction
        q = separation_scores(new_grads, mem_grads[compared])
        assert torch.allclose(q, torch.full((4,), 2.0))
        assert buf.add(stream(100 + 4 * step, 4), q).tolist() == [-1] * 4
    assert all(torch.equal(before[k], buf.data[k]) for k in before)
    # q = 1 exactly (orthogonal to every compared gradient) is not admitted either: the rule is q < 1
    assert buf.add(stream(900, 5), torch.ones(5)).tolist() == [-1] * 5


def test_separation_replacement_probabilities() -> None:
    """Candidate i w.p. q_i / sum q, replaced w.p. q_i / (q_i + q_j): chi-square over the 5 outcomes."""
    from scipy.stats import chisquare  # here: scipy.stats takes 1.4 s to import in every test worker
    hand = [0.2, 0.5, 1.0, 1.8]
    q_j = 0.6
    buf = full_buffer(hand, seed=42)
    q = torch.tensor(hand)
    qd = q.double()

    def outcome_probs(coin: torch.Tensor) -> np.ndarray:
        p_slot = qd / qd.sum() * coin
        return torch.cat([p_slot, (1 - p_slot.sum()).reshape(1)]).numpy()  # slots 0..3, then "kept out"

    trials = 3000
    counts = np.zeros(5)
    for t in range(trials):
        buf.scores[:] = q
        slot = int(buf.add(stream(10 + t, 1), torch.tensor([q_j]))[0])
        counts[slot] += 1
        if slot >= 0:
            assert buf.scores[slot] == pytest.approx(q_j)  # the new item keeps its own score
            assert int(buf.data["sample_id"][slot]) == 10 + t
    assert chisquare(counts, outcome_probs(qd / (qd + q_j)) * trials).pvalue > 1e-3
    # the test has power: the swapped coin q_j / (q_i + q_j) is rejected
    assert chisquare(counts, outcome_probs(q_j / (qd + q_j)) * trials).pvalue < 1e-6


def test_compared_slots_are_distinct_filled_slots() -> None:
    buf = SeparationBuffer(20, torch.Generator().manual_seed(3), compare=8)
    buf.add(stream(0, 5), torch.ones(5))
    assert sorted(buf.draw(0)[0].tolist()) == [0, 1, 2, 3, 4]  # fewer than B: all of them
    buf.add(stream(5, 15), torch.ones(15))
    seen = set()
    for _ in range(50):
        slots = buf.draw(0)[0].tolist()
        assert len(slots) == 8 and len(set(slots)) == 8 and all(0 <= s < 20 for s in slots)
        seen.update(slots)
    assert seen == set(range(20))


def test_separation_state_dict_round_trip() -> None:
    buf = full_buffer([0.3, 0.6, 0.9])
    buf.add(stream(3, 4), torch.tensor([0.2, 0.4, 0.1, 0.5]))
    state = buf.state_dict()
    assert torch.equal(state["scores"], buf.scores)
    other = SeparationBuffer(3, torch.Generator(), compare=8)
    other.load_state_dict(state)
    assert torch.equal(other.scores, buf.scores) and (other.size, other.seen) == (buf.size, buf.seen)
    assert all(torch.equal(other.data[k], buf.data[k]) for k in buf.data)
    other.generator.set_state(buf.generator.get_state())
    q = torch.tensor([0.05, 0.3, 0.7])
    assert torch.equal(buf.add(stream(20, 3), q), other.add(stream(20, 3), q))
    assert torch.equal(other.scores, buf.scores)
