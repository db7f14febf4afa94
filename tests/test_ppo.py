"""CaRL's network (Beta policy, critic-only inputs, checkpoints), PPO's GAE, determinism, resume and learning on the
toy environment of ``tests/toy_env.py``, and the training-curves figure."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from toy_env import ToyDriveEnv

from nutruck.learning.ppo import PPOConfig, compute_gae, make_storage, train
from nutruck.planning.carl import CarlNetwork, load_policy, save_policy
from nutruck.planning.carl.network import beta_entropy, beta_log_prob, beta_mode
from nutruck.report.curves import plot_training_curves

VECTOR_SHAPES = {"measurements": (5,), "vector": (7,), "value": (4,)}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread: the tiny matrices here gain nothing from two, and on a loaded 2-core machine every
    two-thread parallel region waits for a time slice (the tests ran 10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small_config(**kw) -> PPOConfig:
    """CaRL's PPO with a test-sized batch and network."""
    base = dict(total_timesteps=4 * 256, total_batch_size=256, minibatch_size=64, hidden=32, seed=3, checkpoint_interval=0)
    return PPOConfig(**{**base, **kw})


def random_obs(shapes: dict, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.randint(0, 256, (n, *s), dtype=torch.uint8, generator=g) if k == "raster" else torch.randn((n, *s), generator=g))
            for k, s in shapes.items()}


def sharp_network(seed: int = 0) -> CarlNetwork:
    """A vector network whose policy output is scaled up, so that alpha and beta spread over (1, ~10)."""
    torch.manual_seed(seed)
    net = CarlNetwork(VECTOR_SHAPES, action_dim=3, hidden=32)
    with torch.no_grad():
        net.policy_head[-1].weight.mul_(300.0)
    return net


def params_of(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


# --- the Beta policy ------------------------------------------------------------------------------------------


def test_beta_log_prob_and_entropy_match_torch():
    g = torch.Generator().manual_seed(1)
    a, b = 1.0 + 9.0 * torch.rand(500, generator=g), 1.0 + 9.0 * torch.rand(500, generator=g)
    x = torch.rand(500, generator=g).clamp(1e-4, 1 - 1e-4)
    ref = torch.distributions.Beta(a, b)
    torch.testing.assert_close(beta_log_prob(x, a, b), ref.log_prob(x), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(beta_entropy(a, b), ref.entropy(), rtol=1e-5, atol=1e-5)


def test_network_log_prob_is_the_beta_density_of_the_action():
    net = sharp_network()
    obs = random_obs(VECTOR_SHAPES, 64)
    action, logprob, entropy, value = net.get_action_and_value(obs)
    assert action.shape == (64, 3) and logprob.shape == entropy.shape == value.shape == (64,)
    assert action.min() >= -1 and action.max() <= 1
    alpha, beta = net.beta_parameters(net.features(obs))
    ref = torch.distributions.Beta(alpha, beta)
    torch.testing.assert_close(logprob, ref.log_prob((action + 1) / 2).sum(-1), rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(entropy, ref.entropy().sum(-1), rtol=1e-5, atol=1e-5)
    # evaluating the sampled action gives the same log-prob
    _, logprob2, _, value2 = net.get_action_and_value(obs, action)
    torch.testing.assert_close(logprob2, logprob, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(value2, value)


def test_deterministic_action_is_the_density_argmax():
    net = sharp_network(2)
    obs = random_obs(VECTOR_SHAPES, 8, seed=4)
    alpha, beta = net.beta_parameters(net.features(obs))
    assert alpha.min() > 1 and beta.min() > 1 and (alpha - beta).abs().max() > 1  # far from symmetric
    grid = torch.linspace(1e-5, 1 - 1e-5, 200_001, dtype=torch.float64)
    dens = beta_log_prob(grid[:, None, None], alpha.double()[None], beta.double()[None])  # (G, 8, 3)
    argmax = grid[dens.argmax(0)]
    mode = net.act_deterministic(obs)
    torch.testing.assert_close((mode.double() + 1) / 2, argmax, rtol=0, atol=2e-5)
    torch.testing.assert_close(beta_mode(alpha, beta), (mode + 1) / 2)


def test_sample_mean_follows_the_beta():
    torch.manual_seed(5)
    net = sharp_network(3)
    obs = {k: v[:1].expand(20_000, *v.shape[1:]) for k, v in random_obs(VECTOR_SHAPES, 1, seed=6).items()}
    action, *_ = net.get_action_and_value(obs)
    alpha, beta = net.beta_parameters(net.features({k: v[:1] for k, v in obs.items()}))
    torch.testing.assert_close(((action + 1) / 2).mean(0), (alpha / (alpha + beta))[0], rtol=0, atol=0.01)


def test_value_inputs_reach_only_the_critic():
    net = sharp_network(4)
    obs = random_obs(VECTOR_SHAPES, 16)
    other = dict(obs, value=obs["value"] + 5.0)
    action = torch.rand(16, 3) * 2 - 1
    _, lp1, _, v1 = net.get_action_and_value(obs, action)
    _, lp2, _, v2 = net.get_action_and_value(other, action)
    assert torch.equal(lp1, lp2) and torch.equal(net.act_deterministic(obs), net.act_deterministic(other))
    assert not torch.allclose(v1, v2)


def test_raster_network_is_carls_cnn():
    shapes = {"raster": (9, 256, 256), "measurements": (10,), "value": (4,)}
    net = CarlNetwork(shapes, action_dim=2)
    with torch.no_grad():
        assert net.encoder(torch.zeros(1, 9, 256, 256)).shape == (1, 1024)  # 256 x 2 x 2
        action, logprob, _, value = net.get_action_and_value(random_obs(shapes, 2))
    assert action.shape == (2, 2) and value.shape == (2,)
    convs = [m for m in net.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (8, 5, 2), (16, 5, 2), (24, 5, 2), (32, 5, 2), (64, 3, 2), (128, 3, 1), (256, 3, 1)]


def test_policy_checkpoint_round_trip(tmp_path):
    net = sharp_network(5)
    path = save_policy(tmp_path / "p.pt", net, "A4", config={"note": "x"}, global_step=7)
    loaded, meta = load_policy(path)
    assert meta["pattern"] == "A4" and meta["obs_kind"] == "vector" and meta["global_step"] == 7 and meta["hidden"] == 32
    obs = random_obs(VECTOR_SHAPES, 10)
    assert torch.equal(loaded.act_deterministic(obs), net.act_deterministic(obs))


# --- PPO --------------------------------------------------------------------------------------------------------


def test_gae_stops_at_episode_starts():
    # one slot, 3 steps; obs[2] starts a new episode (step 1 ended the first one)
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [0.25], [1.0]])
    dones = torch.tensor([[0.0], [0.0], [1.0]])
    g, lam = 0.9, 0.8
    adv, ret = compute_gae(rewards, values, dones, next_value=torch.tensor([2.0]), next_done=torch.tensor([False]), gamma=g, lam=lam)
    d2 = 3.0 + g * 2.0 - 1.0
    d1 = 2.0 - 0.25  # no bootstrap into the next episode
    d0 = 1.0 + g * 0.25 - 0.5
    expected = torch.tensor([[d0 + g * lam * d1], [d1], [d2]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_same_seed_same_first_update(tmp_path):
    runs = []
    for i in range(2):
        model = train(ToyDriveEnv(num_envs=8), small_config(total_timesteps=256), tmp_path / f"r{i}", progress=False)
        runs.append(params_of(model))
    assert all(torch.equal(a, b) for a, b in zip(*runs))
    other = train(ToyDriveEnv(num_envs=8), small_config(total_timesteps=256, seed=4), tmp_path / "r2", progress=False)
    assert not all(torch.equal(a, b) for a, b in zip(runs[0], params_of(other)))


def _losses(run_dir) -> list[tuple]:
    with open(run_dir / "train.csv") as f:
        return [(r["global_step"], r["update"], r["pg_loss"], r["v_loss"], r["approx_kl"], r["mean_return"]) for r in csv.DictReader(f)]


def test_resume_continues_bitwise(tmp_path):
    cfg = small_config(total_timesteps=6 * 256)
    whole = train(ToyDriveEnv(num_envs=8), cfg, tmp_path / "whole", progress=False)
    train(ToyDriveEnv(num_envs=8), cfg, tmp_path / "parts", progress=False, stop_after_updates=3)
    ckpt = torch.load(tmp_path / "parts" / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["update"] == 3 and ckpt["global_step"] == 3 * 256
    resumed = train(ToyDriveEnv(num_envs=8), cfg, tmp_path / "parts", progress=False)  # a fresh env object
    assert all(torch.equal(a, b) for a, b in zip(params_of(whole), params_of(resumed)))
    assert _losses(tmp_path / "whole") == _losses(tmp_path / "parts")
    # a config that changes the run is refused
    with pytest.raises(ValueError, match="other settings"):
        train(ToyDriveEnv(num_envs=8), small_config(total_timesteps=6 * 256, learning_rate=1e-3), tmp_path / "parts", progress=False)


def test_resume_with_an_env_that_restarts_its_episodes(tmp_path):
    """TruckEnv restarts every slot after ``load_state_dict``: the run resumes with the same update count and
    the same RNG streams, but the interrupted episodes are gone, so the parameters differ from an uninterrupted run."""
    cfg = small_config(total_timesteps=4 * 256)
    whole = train(ToyDriveEnv(num_envs=8, restore_episodes=False), cfg, tmp_path / "whole", progress=False)
    train(ToyDriveEnv(num_envs=8, restore_episodes=False), cfg, tmp_path / "parts", progress=False, stop_after_updates=2)
    resumed = train(ToyDriveEnv(num_envs=8, restore_episodes=False), cfg, tmp_path / "parts", progress=False)
    assert [r[:2] for r in _losses(tmp_path / "parts")] == [r[:2] for r in _losses(tmp_path / "whole")]
    assert _losses(tmp_path / "parts")[:2] == _losses(tmp_path / "whole")[:2]
    assert not all(torch.equal(a, b) for a, b in zip(params_of(whole), params_of(resumed)))


def test_raster_training_keeps_uint8_storage(tmp_path):
    env = ToyDriveEnv(num_envs=2, obs_kind="raster")
    storage = make_storage(env, 4)
    assert storage["obs"]["raster"].dtype == torch.uint8 and storage["obs"]["raster"].shape == (4, 2, 9, 256, 256)
    assert storage["obs"]["measurements"].dtype == torch.float32
    model = train(env, small_config(total_timesteps=8, total_batch_size=8, minibatch_size=4), tmp_path, progress=False)
    assert model.obs_kind == "raster"
    policy, meta = load_policy(tmp_path / "checkpoints" / "latest.pt")
    assert meta["obs_kind"] == "raster" and meta["obs_shapes"]["raster"] == [9, 256, 256]


def test_checkpoint_evals_and_policy_round_trip(tmp_path):
    calls = []

    def eval_fn(policy, global_step):
        calls.append(global_step)
        assert not policy.training
        return {"epar": global_step / 1000.0, "nrs": 0.5}

    env = ToyDriveEnv(num_envs=8, action_dim=4)
    model = train(env, small_config(total_timesteps=5 * 256, eval_interval=2, checkpoint_interval=2), tmp_path, eval_fn=eval_fn, progress=False)
    assert calls == [512, 1024, 1280]
    with open(tmp_path / "evals.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in rows] == calls and set(rows[0]) == {"global_step", "wall_s", "epar", "nrs"}
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["latest.pt", "step_00000512.pt", "step_00001024.pt"]
    with open(tmp_path / "train.csv") as f:
        train_rows = list(csv.DictReader(f))
    assert len(train_rows) == 5 and "mean_progress" in train_rows[0] and float(train_rows[-1]["lr"]) == pytest.approx(2.5e-4 / 5)
    policy, meta = load_policy(tmp_path / "checkpoints" / "latest.pt")
    assert meta["pattern"] == "A4" and meta["global_step"] == 1280 and meta["config"]["clip_coef"] == 0.1
    obs = env.reset(seed=9)
    assert torch.equal(policy.act_deterministic(obs), model.act_deterministic(obs))


def test_ppo_learns_to_drive_forward(tmp_path):
    """The initial policy (Beta(1.7, 1.7): mean acceleration 0) covers about a quarter of the route (mean return
    20-35 of 100); 25 updates of 512 samples (12,800 env steps, ~6 s of one CPU core) bring it above 90 (seeds 1-3
    reach 98-100). CaRL's settings but for the test-sized batch, a narrow network (hidden 64) and lr 1e-3 (with
    CaRL's 2.5e-4 this budget ends near 65)."""
    cfg = PPOConfig(total_timesteps=25 * 512, total_batch_size=512, minibatch_size=128, hidden=64, learning_rate=1e-3, seed=1,
                    checkpoint_interval=0, stats_window=1, save_interval=25)
    train(ToyDriveEnv(num_envs=16, action_dim=2), cfg, tmp_path, progress=False)
    with open(tmp_path / "train.csv") as f:
        returns = [float(r["mean_return"]) for r in csv.DictReader(f)]
    first, last = returns[0], sum(returns[-3:]) / 3
    assert not math.isnan(first) and first < 40
    assert last > 90 and last > first + 50, returns


# --- the figure -------------------------------------------------------------------------------------------------


def test_training_curves_png(tmp_path):
    for name, scale in (("run_a2", 1.0), ("run_a12", 0.5)):
        d = tmp_path / name
        d.mkdir()
        with open(d / "evals.csv", "w") as f:
            f.write("global_step,wall_s,epar,nrs,cls_safe,score\n")
            for i in range(1, 5):
                f.write(f"{i * 4096},{i * 2.0},{0.2 * i * scale},{0.1 * i},{0.15 * i},0.3\n")
    out = plot_training_curves([tmp_path / "run_a2", tmp_path / "run_a12"], tmp_path / "fig" / "curves.png")
    assert out.exists() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    with pytest.raises(ValueError):
        d = tmp_path / "empty"
        d.mkdir()
        (d / "evals.csv").write_text("global_step,wall_s,foo\n1,1,1\n")
        plot_training_curves([d], tmp_path / "x.png")
