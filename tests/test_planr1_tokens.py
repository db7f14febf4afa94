"""Plan-R1's motion tokens: the tokeniser against a hand-made vocabulary, invalid intervals, decoding, the file
format, and the round trip on the shipped scenes' recorded tracks with the shipped vocabulary."""

from pathlib import Path

import pytest
import torch

from nutruck.planning.planr1.tokens import (
    AGENT_TYPE_NAMES,
    MotionVocabulary,
    backfill_current,
    decode,
    interval_motions,
    tokenize,
    wrap_angle,
)

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "planr1-tokens-1024.pt"


def tiny_vocab() -> MotionVocabulary:
    """Four tokens per type: stand still, 1 m, 2 m straight, and 2 m with a 0.2 rad left turn."""
    t = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.2, 0.2]])
    return MotionVocabulary(torch.stack([t, t * 0.5, t]))


def track_from_tokens(vocab, tokens, agent_type=0, start=(3.0, -1.0, 0.4)):
    """A 10 Hz track whose every 5th sample follows ``tokens`` exactly (samples between interpolated)."""
    pos, head = decode(vocab, torch.tensor([tokens]), torch.tensor([agent_type]), torch.tensor([start[:2]]), torch.tensor([start[2]]))
    knots_xy = torch.cat([torch.tensor([start[:2]]), pos[0]])
    knots_h = torch.cat([torch.tensor([start[2]]), head[0]])
    w = torch.arange(5) / 5.0
    xy = torch.cat([(knots_xy[:-1, None] * (1 - w[:, None]) + knots_xy[1:, None] * w[:, None]).reshape(-1, 2), knots_xy[-1:]])
    h = torch.cat([(knots_h[:-1, None] * (1 - w) + knots_h[1:, None] * w).reshape(-1), knots_h[-1:]])
    return xy, h


def test_exact_tokens_of_a_track_made_of_tokens():
    vocab = tiny_vocab()
    seq = [1, 2, 3, 0, 3, 2, 1]
    for agent_type in (0, 1):
        xy, h = track_from_tokens(vocab, seq, agent_type)
        out = tokenize(vocab, xy[None], h[None], torch.ones(1, len(h), dtype=torch.bool), torch.tensor([agent_type]))
        assert out.token[0].tolist() == seq
        assert out.token_valid.all() and out.valid.all()
        assert torch.allclose(out.position[0], xy[5::5], atol=1e-5)
        assert torch.allclose(out.heading[0], wrap_angle(h[5::5]), atol=1e-6)


def test_anchored_on_the_reconstruction_no_drift():
    """1.4 m per interval with tokens of 0, 1 and 2 m: the nearest token to each raw motion (1 m) would fall
    behind by 0.4 m an interval; anchored on the reconstruction the error stays below half a token."""
    vocab = MotionVocabulary(torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]).expand(3, 3, 3).clone())
    T = 51
    xy = torch.stack([torch.arange(T) * 0.28, torch.zeros(T)], -1)
    out = tokenize(vocab, xy[None], torch.zeros(1, T), torch.ones(1, T, dtype=torch.bool), torch.tensor([0]))
    err = (out.position[0, :, 0] - xy[5::5, 0]).abs()
    assert err.max() <= 0.5 + 1e-6
    assert set(out.token[0].tolist()) == {1, 2}
    assert (out.token[0] == 2).sum() == 4  # 14 m in 10 intervals: four 2 m tokens and six 1 m ones


def test_invalid_intervals_restart_at_the_recorded_pose():
    vocab = tiny_vocab()
    xy, h = track_from_tokens(vocab, [1, 1, 1, 1, 1, 1])
    valid = torch.ones(len(h), dtype=torch.bool)
    valid[10] = False  # the sample ending interval 1 and starting interval 2
    xy_shift = xy.clone()
    xy_shift[15:] += torch.tensor([0.3, 0.3])  # the track re-appears off the token grid
    out = tokenize(vocab, xy_shift[None], h[None], valid[None], torch.tensor([0]))
    assert out.token_valid[0].tolist() == [True, False, False, True, True, True]
    assert out.valid[0].tolist() == [True, False, True, True, True, True]
    assert torch.allclose(out.position[0, 2], xy_shift[15])  # restarts at the recorded pose
    assert torch.allclose(out.position[0, 1], torch.zeros(2))  # invalid samples read as zeros


def test_backfill_current_from_velocity():
    T = 21
    xy = torch.zeros(1, T, 2)
    xy[0, 20] = torch.tensor([10.0, 2.0])
    vel = torch.zeros(1, T, 2)
    vel[0, 20] = torch.tensor([4.0, 0.0])
    valid = torch.zeros(1, T, dtype=torch.bool)
    valid[0, 18:] = True
    h = torch.full((1, T), 0.3)
    p2, h2, v2 = backfill_current(xy, h, vel, valid, current=20)
    assert v2[0, 15] and torch.allclose(p2[0, 15], torch.tensor([8.0, 2.0])) and h2[0, 15] == h[0, 20]
    assert not valid[0, 15]  # inputs untouched


def test_decode_is_the_reconstruction():
    vocab = tiny_vocab()
    g = torch.Generator().manual_seed(0)
    tok = torch.randint(0, 4, (2, 3, 8), generator=g)
    types = torch.tensor([[0, 1, 2], [2, 1, 0]])
    start = torch.randn(2, 3, 2, generator=g)
    head0 = torch.randn(2, 3, generator=g)
    pos, head = decode(vocab, tok, types, start, head0)
    assert pos.shape == (2, 3, 8, 2) and head.shape == (2, 3, 8)
    m = vocab.lookup(tok[0, 1, 0], types[0, 1])
    c, s = torch.cos(head0[0, 1]), torch.sin(head0[0, 1])
    assert torch.allclose(pos[0, 1, 0], start[0, 1] + torch.stack([c * m[0] - s * m[1], s * m[0] + c * m[1]]), atol=1e-6)


def test_file_format_round_trip(tmp_path):
    vocab = tiny_vocab()
    vocab.save(tmp_path / "v.pt")
    raw = torch.load(tmp_path / "v.pt", weights_only=True)
    assert set(raw) == set(AGENT_TYPE_NAMES) and raw["Pedestrian"].shape == (4, 3) and raw["Pedestrian"].dtype == torch.float32
    assert torch.equal(MotionVocabulary.load(tmp_path / "v.pt").table, vocab.table)


def test_interval_motions_in_the_start_frame():
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]])
    h = torch.tensor([[0.0, 0.5, torch.pi / 2]])
    m, ok = interval_motions(xy, h, torch.ones(1, 3, dtype=torch.bool), interval=1)
    assert torch.allclose(m[0, 0], torch.tensor([1.0, 0.0, 0.5]))
    assert ok.all()


@pytest.mark.skipif(not SHIPPED.exists(), reason="the shipped vocabulary is not built")
def test_round_trip_on_the_shipped_scenes():
    """Every recorded vehicle / pedestrian / bicycle track of the shipped scenes, tokenised with the shipped
    vocabulary: the reconstruction's mean position error under 7 cm (measured 5.5 cm), its largest under 2 m, its
    mean heading error under 0.02 rad (docs/planr1.md, "Motion tokens")."""
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    vocab = MotionVocabulary.load(SHIPPED)
    b = collate(load_scenarios(), crop_radius=None)
    T = (b.agent_xy.shape[2] - 1) // 5 * 5 + 1
    xy, h, v, ty = b.agent_xy[:, :, :T], b.agent_heading[:, :, :T], b.agent_valid[:, :, :T], b.agent_type
    keep = (ty >= 0) & (ty <= 2)
    out = tokenize(vocab, xy, h, v & keep[..., None], ty)
    m = out.token_valid
    perr = torch.linalg.vector_norm(out.position - xy[:, :, 5::5], dim=-1)[m]
    herr = wrap_angle(out.heading - h[:, :, 5::5]).abs()[m]
    assert m.sum() > 10000
    msg = f"position mean {perr.mean():.4f} max {perr.max():.3f} m, heading mean {herr.mean():.4f} max {herr.max():.3f} rad"
    assert perr.mean() < 0.07 and herr.mean() < 0.02 and perr.max() < 2.0, msg


def test_k_disks_covers_and_is_deterministic():
    from nutruck.planning.planr1.tokens import box_corners, corner_distance
    from nutruck.planning.planr1.vocabulary import k_disks

    g = torch.Generator().manual_seed(0)
    motion = torch.cat([torch.rand(300, 1, generator=g) * 10, torch.randn(300, 1, generator=g) * 0.2,
                        torch.randn(300, 1, generator=g) * 0.05], 1).double()
    table, eps = k_disks(motion, 32, seed=1)
    assert table.shape == (32, 3) and len(torch.unique(table, dim=0)) == 32
    d = corner_distance(box_corners(motion.float()), box_corners(table)).min(1).values
    assert d.max() <= eps + 1e-5  # every sample within the k-disk radius of a token
    again, _ = k_disks(motion, 32, seed=1)
    other, _ = k_disks(motion, 32, seed=2)
    assert torch.equal(table, again) and not torch.equal(table, other)
    few, eps0 = k_disks(motion[:5], 8, seed=0)  # fewer distinct samples than tokens: all of them, repeated
    assert eps0 == 0.0 and len(torch.unique(few, dim=0)) == 5 and torch.equal(few[5:], few[:3])


def test_build_vocabulary_counts_each_track_once():
    from engine_scenarios import straight_scenario

    from nutruck.planning.planr1.vocabulary import build_vocabulary, track_motions

    s = straight_scenario(speed=8.0, num_steps=41, objects=[dict(x=20.0 + 0.8 * torch.arange(41).numpy(), vx=8.0)])
    m = track_motions([s, s.replace(id=s.id + "@t0")])  # a reassigned copy adds nothing
    assert [len(x) for x in m] == [2 * 36, 0, 0]
    vocab, report = build_vocabulary([s], size=4, mirror=False)
    assert vocab.table.shape == (3, 4, 3) and report.samples == [72, 0, 0] and report.distinct[0] == 1
    assert torch.allclose(vocab.table[0, 0], torch.tensor([4.0, 0.0, 0.0]), atol=1e-5)
