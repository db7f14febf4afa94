"""Plan-R1's network: parity with the original (its numbers in tests/data/planr1/, made by
tools/parity/planr1/run.sh ... fixture), parameter counts, the KV cache, padding and masks, checkpoints."""

from pathlib import Path

import pytest
import torch

from nutruck.planning.planr1 import PlanR1Inputs, cat
from nutruck.planning.planr1.convert import convert_state_dict, load_checkpoint, load_original_checkpoint, save_checkpoint
from nutruck.planning.planr1.model import PlanR1, PlanR1Config, PlanR1Network, next_token_targets, token_loss
from nutruck.planning.planr1.rollout import rollout, sample_top_k_top_p, transition, vocabulary_table
from nutruck.planning.planr1.synthetic import random_batch, random_scene

DATA = Path(__file__).parent / "data" / "planr1"
SMALL = PlanR1Config(num_tokens=64, hidden_dim=16, num_heads=2, num_attn_layers=2)


def small_net(seed: int = 0) -> PlanR1Network:
    torch.manual_seed(seed)
    net = PlanR1Network(SMALL)
    with torch.no_grad():  # move the layer norms and biases off 1 and 0 so that they matter
        for name, p in net.named_parameters():
            if name.endswith("bias") or "norm" in name or ".mlp.1." in name:
                p.add_(0.1 * torch.randn_like(p))
    return net.eval()


def small_vocab(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.rand(64, 3, generator=g) * torch.tensor([10.0, 1.0, 0.4]) - torch.tensor([1.0, 0.5, 0.2])
            for k in ("Vehicle", "Pedestrian", "Bicycle")}


@pytest.fixture(scope="module")
def fixture():
    inputs = PlanR1Inputs.from_dict(torch.load(DATA / "inputs.pt"))
    ref = torch.load(DATA / "original_outputs.pt")
    model = load_original_checkpoint(DATA / "original.ckpt")
    return inputs, ref, model, torch.load(DATA / "vocab.pt")


def test_logits_equal_the_originals(fixture):
    inputs, ref, model, _ = fixture
    with torch.no_grad():
        logits = model.pred(inputs)
    av = inputs.agent_valid
    assert logits.shape == ref["logits"].shape
    assert (logits - ref["logits"])[av].abs().max() < 1e-5
    assert ref["logits"][av].abs().max() > 0.1   # the reference is not trivially zero


def test_rollout_equals_the_originals(fixture):
    inputs, ref, model, vocab = fixture
    av = inputs.agent_valid
    with torch.no_grad():
        out = rollout(model.pred, inputs.intervals(0, 4), vocab, return_logits=True)
    assert (out.logits - ref["rollout_logits"])[av].abs().max() < 1e-5
    assert torch.equal(out.token[av], ref["rollout_token"][av])
    assert (out.position - ref["rollout_position"])[av].abs().max() < 1e-5
    assert (out.heading - ref["rollout_heading"])[av].abs().max() < 1e-5
    assert torch.equal(out.valid[av], ref["rollout_valid"][av])
    # the agent absent at the current interval stays absent
    assert not bool(out.valid[0, inputs.agent_valid[0].sum() - 1].any())


def test_parameter_counts_of_the_original_configuration():
    model = PlanR1()
    assert sum(p.numel() for p in model.pred.parameters()) == 5_036_288
    assert sum(p.numel() for p in model.parameters()) == 10_072_576
    state = model.state_dict()
    assert len(state) == 964
    assert state["pred.backbone.k2k_t_attn_layers.0.q.weight"].shape == (128, 128)
    assert state["plan.decoder_head.mlp.3.weight"].shape == (1024, 128)


def test_converter_maps_every_original_key():
    model = PlanR1(SMALL)
    original = {k.replace("pred.", "pred_", 1).replace("plan.", "plan_", 1): v for k, v in model.state_dict().items()}
    assert "pred_backbone.k2k_t_attn_layers.0.q.weight" in original
    assert convert_state_dict(original).keys() == model.state_dict().keys()
    with pytest.raises(KeyError):
        convert_state_dict({"model.x": torch.zeros(1)})


def test_kv_cache_equals_recompute():
    net, vocab = small_net(), small_vocab()
    x = random_batch(torch.Generator().manual_seed(3), 2, num_agents=7, num_lanes=9, num_other_polygons=5,
                     num_tokens=64)
    with torch.no_grad():  # 10 steps: past the 7-interval temporal window, so the cache's rolling is exercised
        fast = rollout(net, x.intervals(0, 4), vocab, num_steps=10, return_logits=True)
        slow = rollout(net, x.intervals(0, 4), vocab, num_steps=10, use_cache=False, return_logits=True)
    assert torch.equal(fast.token, slow.token)
    assert (fast.logits - slow.logits).abs().max() < 1e-5
    assert (fast.position - slow.position).abs().max() < 1e-5


def test_plan_network_drives_only_the_ego():
    pred, plan, vocab = small_net(0), small_net(1), small_vocab()
    x = random_batch(torch.Generator().manual_seed(4), 2, num_agents=6, num_lanes=6, num_other_polygons=3,
                     num_tokens=64).intervals(0, 4)
    with torch.no_grad():
        alone = rollout(pred, x, vocab, num_steps=1, return_logits=True)
        both = rollout(pred, x, vocab, num_steps=1, plan=plan, return_logits=True)
        plan_logits = plan(x)[:, 0, -1]
    assert torch.equal(both.logits[:, 1:], alone.logits[:, 1:])
    assert torch.allclose(both.logits[:, 0, 0], plan_logits, atol=1e-5)


def test_batch_of_two_equals_each_alone():
    net = small_net()
    g = torch.Generator().manual_seed(5)
    a = random_scene(g, num_agents=5, num_lanes=6, num_other_polygons=2, num_tokens=64, max_segments=6)
    b = random_scene(g, num_agents=9, num_lanes=12, num_other_polygons=6, num_tokens=64, max_segments=10)
    both = cat([a, b])
    assert both.num_agents == 9 and both.num_polygons == 18 and both.num_segments == 10
    with torch.no_grad():
        la, lb, lab = net(a), net(b), net(both)
    assert (lab[0, :5] - la[0]).abs().max() < 1e-5
    assert (lab[1] - lb[0]).abs().max() < 1e-5


def test_masked_entries_do_not_leak():
    net = small_net()
    x = random_scene(torch.Generator().manual_seed(6), num_agents=8, num_lanes=9, num_other_polygons=4,
                     num_tokens=64)
    with torch.no_grad():
        base = net(x)
        y = PlanR1Inputs(**x.as_dict())
        y.position = x.position.clone()
        y.heading = x.heading.clone()
        invalid = ~x.pose_valid
        y.position[invalid] += 7.0                         # poses that are not valid must not matter ...
        y.heading[invalid] += 1.0
        y.segment_length = torch.where(x.segment_valid, x.segment_length, torch.full_like(x.segment_length, 9.0))
        moved = net(y)
        # ... to any valid (agent, interval)
        assert (moved - base)[x.pose_valid].abs().max() < 1e-5
        far = PlanR1Inputs(**x.as_dict())                  # an agent 1 km away is seen by no one:
        far.position = x.position.clone()
        far.position[0, 2] += 1000.0
        other = PlanR1Inputs(**far.as_dict())              # what it does does not matter to the others
        other.token = x.token.clone()
        other.token[0, 2] = (x.token[0, 2] + 17) % 64
        other.agent_box = x.agent_box.clone()
        other.agent_box[0, 2] += 1.0
        a, b = net(far), net(other)
    others = torch.ones(8, dtype=torch.bool)
    others[2] = False
    assert (a - b)[0, others].abs().max() < 1e-5
    assert (a - b)[0, 2].abs().max() > 1e-3


def test_dropout_only_in_train_mode():
    net = small_net()
    x = random_scene(torch.Generator().manual_seed(7), num_agents=5, num_lanes=6, num_other_polygons=2,
                     num_tokens=64)
    with torch.no_grad():
        assert torch.equal(net(x), net(x))
        net.train()
        assert not torch.equal(net(x), net(x))
    net.eval()


def test_training_loss_and_gradients():
    net = small_net().train()
    x = random_batch(torch.Generator().manual_seed(8), 2, num_agents=5, num_lanes=6, num_other_polygons=2,
                     num_tokens=64)
    target, mask = next_token_targets(x)
    assert not bool(mask[:, :, -1].any())
    assert torch.equal(target[:, :, 0], x.token[:, :, 1])
    loss = token_loss(net(x), x)
    loss.backward()
    assert torch.isfinite(loss) and loss > 0
    assert net.backbone.k2k_t_attn_layers[0].edge_k.weight.grad.abs().sum() > 0
    assert net.map_encoder.g2g_attn_layer.edge_v.weight.grad.abs().sum() > 0


def test_own_checkpoint_round_trip(tmp_path):
    model = PlanR1(SMALL)
    save_checkpoint(model, tmp_path / "m.pt", vocabulary=small_vocab())
    loaded, blob = load_checkpoint(tmp_path / "m.pt")
    assert loaded.cfg == SMALL and "vocabulary" in blob
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    original, _ = load_checkpoint(DATA / "original.ckpt")      # an original checkpoint is recognised too
    assert original.cfg.hidden_dim == 16


def test_sampling_and_transition():
    logits = torch.tensor([[0.0, 3.0, 1.0, 2.0]])
    assert int(sample_top_k_top_p(logits, top_k=1)) == 1
    g = torch.Generator().manual_seed(0)
    draws = sample_top_k_top_p(logits.expand(500, 4), top_k=2, generator=g)
    assert set(draws.tolist()) == {1, 3}
    table = vocabulary_table(small_vocab())
    table[0, 5] = torch.tensor([2.0, 1.0, 0.5])
    pos, head = transition(torch.tensor([[1.0, 1.0]]), torch.tensor([torch.pi / 2]), torch.tensor([5]),
                           torch.tensor([0]), table)
    assert torch.allclose(pos, torch.tensor([[0.0, 3.0]]), atol=1e-6)
    assert torch.allclose(head, torch.tensor([torch.pi / 2 + 0.5]))


def test_inputs_are_validated():
    x = random_scene(torch.Generator().manual_seed(9), num_agents=4, num_lanes=3, num_other_polygons=1)
    d = x.as_dict()
    d["agent_box"] = torch.zeros(1, 4, 3)
    with pytest.raises(ValueError, match="agent_box"):
        PlanR1Inputs.from_dict(d)
    d = x.as_dict()
    d["polygon_type"] = d["polygon_type"].int()
    with pytest.raises(ValueError, match="dtype"):
        PlanR1Inputs.from_dict(d)
    assert x.take([0]).batch_size == 1 and x.intervals(0, 4).num_intervals == 4


def test_ego_alone_and_no_map():
    net, vocab = small_net(), small_vocab()
    x = random_scene(torch.Generator().manual_seed(10), num_agents=1, num_lanes=3, num_other_polygons=1, num_tokens=64)
    d = x.as_dict()
    for k, v in d.items():  # the same scene without polygons
        if k.startswith(("polygon_left", "polygon_right", "polygon_incoming", "polygon_outgoing")):
            d[k] = v[:, :0, :0]
        elif k.startswith(("polygon", "segment")):
            d[k] = v[:, :0]
    bare = PlanR1Inputs.from_dict(d)
    with torch.no_grad():
        for inputs in (x, bare):
            assert torch.isfinite(net(inputs)).all()
            out = rollout(net, inputs.intervals(0, 4), vocab, num_steps=3)
            assert out.position.shape == (1, 1, 3, 2) and torch.isfinite(out.position).all()


def test_gathered_edges_equal_the_dense_implementation():
    """The edge lists (only the pairs within the radii, only the valid agents) give what the dense, padded
    implementation gave (tests/data/planr1/dense_reference.pt, tools/parity/planr1/dense_reference.py) on three
    shipped scenes where most pairs are masked: the forward's logits and a 10-token rollout of the pair."""
    ref = torch.load(DATA / "dense_reference.pt")
    assert ref["agent_pairs"][0] < 0.1 * ref["agent_pairs"][1] and ref["map_pairs"][0] < 0.05 * ref["map_pairs"][1]
    inputs = PlanR1Inputs.from_dict(ref["inputs"])
    model = PlanR1(PlanR1Config(**ref["config"]))
    model.pred.load_state_dict(ref["pred"])
    model.plan.load_state_dict(ref["plan"])
    av = inputs.agent_valid
    with torch.no_grad():
        logits = model.eval().pred(inputs)
        out = rollout(model.pred, inputs.intervals(0, 4), ref["vocabulary"], num_steps=10, plan=model.plan,
                      return_logits=True)
    assert (logits[av] - ref["logits"]).abs().max() < 1e-5
    assert (out.logits[av] - ref["rollout_logits"]).abs().max() < 1e-5
    assert torch.equal(out.token[av], ref["rollout_token"])
    assert (out.position[av] - ref["rollout_position"]).abs().max() < 1e-4
    assert (out.heading[av] - ref["rollout_heading"]).abs().max() < 1e-5
