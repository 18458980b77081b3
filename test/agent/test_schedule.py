"""The RT-HCP learning schedule: when it updates what, imagination, and resume."""
import dataclasses

import numpy as np
import pytest
import torch

from rthcp_core.agent.schedule import Learner
from rthcp_core.config import ModelConfig, RunConfig, ScheduleConfig, TD3Config
from rthcp_core.storage.checkpoint import load_checkpoint, save_checkpoint
from rthcp_core.system.twin import FurutaTwinEnv


def _config(**schedule):
    sched = dict(total_steps=2000, learning_starts=300, model_fit_first=300,
                 model_fit_every=400, imagination_every=400, imagination_rollouts=64,
                 imagination_horizon=5, imagination_updates=20)
    sched.update(schedule)
    return RunConfig(schedule=ScheduleConfig(**sched),
                     td3=TD3Config(hidden_sizes=[32, 32], batch_size=64),
                     model=ModelConfig(max_fit_steps=50))


def _fill(learner, steps, seed=0):
    env = FurutaTwinEnv(learner.config.task, learner.config.physics, learner.config.twin)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    episode = 0
    for _ in range(steps):
        action = float(rng.uniform(-1, 1))
        nxt, reward, term, trunc, _ = env.step(np.array([action], np.float32))
        learner.observe(obs, action, reward, nxt, term, episode)
        obs = nxt
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)


def test_no_td3_update_before_learning_starts():
    learner = Learner(_config())
    _fill(learner, 200)
    assert learner.after_step(200) == 0
    _fill(learner, 150, seed=1)
    assert learner.after_step(350) == learner.config.schedule.updates_per_step
    assert learner.stats.td3_updates == 1


def test_model_refit_and_imagination_are_due_by_steps():
    learner = Learner(_config())
    _fill(learner, 350)
    assert learner.between_episodes(350)                 # first fit (>= model_fit_first)
    assert learner.stats.model_fits == 1 and learner.stats.imagination_rounds == 1
    assert np.isfinite(learner.stats.last_model_loss) and learner.stats.last_model_loss > 0
    assert learner.stats.imagined_transitions > 0
    assert not learner.between_episodes(500)             # nothing due yet
    assert learner.between_episodes(760)                 # 410 steps after the first fit
    assert learner.stats.model_fits == 2


def test_imagined_transitions_come_from_the_model():
    learner = Learner(_config())
    _fill(learner, 350)
    learner.fit_model()
    learner.imagine()
    data = learner.imagined.arrays()
    with torch.no_grad():
        predicted = learner.model.step(torch.as_tensor(data["state"], dtype=torch.float32),
                                       torch.as_tensor(data["action"], dtype=torch.float32))
    np.testing.assert_allclose(predicted.numpy(), data["next_state"], atol=1e-5)
    assert (data["episode_id"] == -1).all()


def test_td3_baseline_never_fits_a_model():
    learner = Learner(dataclasses.replace(_config(), algorithm="td3"))
    _fill(learner, 400)
    assert not learner.between_episodes(400)
    assert learner.stats.model_fits == 0


def test_checkpoint_round_trip_resumes_networks_and_data(tmp_path):
    learner = Learner(_config())
    _fill(learner, 350)
    learner.between_episodes(350)
    path = save_checkpoint(tmp_path / "checkpoint_00000350.pt",
                           learner.checkpoint_payload(350, 3))
    restored = Learner(_config())
    meta = restored.load_payload(load_checkpoint(path))
    assert meta["step"] == 350 and meta["episode"] == 3
    assert len(restored.real) == len(learner.real)
    states = torch.as_tensor(learner.real.arrays()["state"][:16], dtype=torch.float32)
    torch.testing.assert_close(restored.agent.policy(states), learner.agent.policy(states))
    actions = torch.zeros(16)
    with torch.no_grad():
        torch.testing.assert_close(restored.model.step(states, actions),
                                   learner.model.step(states, actions))
    # the schedule continues where it stopped: no refit is due right after resuming
    assert not restored.between_episodes(360)


def test_checkpoint_round_trip_keeps_the_learner_counters(tmp_path):
    """summary.json reports these: a resumed run goes on counting, not from zero."""
    learner = Learner(_config())
    _fill(learner, 350)
    learner.between_episodes(350)
    learner.after_step(350)
    path = save_checkpoint(tmp_path / "checkpoint_00000350.pt",
                           learner.checkpoint_payload(350, 3))
    restored = Learner(_config())
    restored.load_payload(load_checkpoint(path))
    kept = ("td3_updates", "model_fits", "imagination_rounds", "last_critic_loss",
            "last_actor_loss", "last_model_loss", "update_seconds", "version")
    assert learner.stats.td3_updates > 20 and learner.stats.model_fits == 1
    assert {k: getattr(restored.stats, k) for k in kept} == \
        {k: getattr(learner.stats, k) for k in kept}
    assert restored.stats.real_transitions == len(restored.real)


def test_a_run_extended_past_its_budget_resumes_its_replay():
    """The buffer is sized from total_steps, so `--steps 30000` after a 20k run has a bigger
    one; resuming keeps the old replay whole in it, and for a shorter budget too."""
    source = Learner(_config(total_steps=20_000))
    _fill(source, 40)
    for total_steps in (30_000, 5_000):
        restored = Learner(_config(total_steps=total_steps))
        restored.load_payload(source.checkpoint_payload(40, 1))
        for key, value in source.real.arrays().items():
            np.testing.assert_array_equal(restored.real.arrays()[key], value, err_msg=key)
        assert restored.real.capacity >= max(total_steps, 10_000)


def test_checkpoint_round_trip_continues_the_learner_random_streams(tmp_path):
    """After a resume, batch sampling and imagination noise go on from where they stopped,
    not from the seed's first draws (the batches of the run's first updates again)."""
    learner = Learner(_config())
    _fill(learner, 350)
    learner.between_episodes(350)                  # draws from both streams
    path = save_checkpoint(tmp_path / "checkpoint_00000350.pt",
                           learner.checkpoint_payload(350, 3))
    restored = Learner(_config())
    restored.load_payload(load_checkpoint(path))
    assert restored.rng.integers(0, 2**62, 4).tolist() == \
        learner.rng.integers(0, 2**62, 4).tolist()
    assert torch.equal(torch.randn(4, generator=restored.generator),
                       torch.randn(4, generator=learner.generator))


class _DriftModel:
    """theta += 0.6 rad a step (the rotor limit is crossed on the 4th), except that rows at
    alpha = 2 stand still (alive to the horizon) and rows at alpha = 1 diverge to NaN from
    their 2nd step."""

    def __init__(self):
        self.calls = 0

    def step(self, state, action):
        self.calls += 1
        nxt = state + torch.tensor([0.6, 0.0, 0.0, 0.0])
        nxt[state[:, 1] == 2.0] = state[state[:, 1] == 2.0]
        if self.calls >= 2:
            nxt[state[:, 1] == 1.0] = float("nan")
        return nxt


def test_imagination_stops_rows_at_termination_and_divergence_and_pays_r_of_s_next():
    from rthcp_core.system import task as task_fn
    config = _config(imagination_rollouts=40, imagination_horizon=6)
    config = dataclasses.replace(config, td3=dataclasses.replace(
        config.td3, exploration_noise_end=3.0))           # large: the clamp must act
    learner = Learner(config)
    for alpha in (0.0, 1.0, 2.0) * 14:                   # 42 start states to draw from
        learner.observe(np.array([0.0, alpha, 0.0, 0.0]), 0.0, 0.0,
                        np.array([0.0, alpha, 0.0, 0.0]), False, 0)
    learner.model = _DriftModel()
    added = learner.imagine()
    data = learner.imagined.arrays()
    hanging, still = data["state"][:, 1] == 0.0, data["state"][:, 1] == 2.0
    n_hanging, n_still = int(hanging.sum()) // 4, int(still.sum()) // 6
    n_diverging = int((data["state"][:, 1] == 1.0).sum())
    assert min(n_hanging, n_still, n_diverging) > 0 and added == len(data["state"])
    # alpha = 0 rows: 4 transitions, the last terminated, none after (while alpha = 2 rows
    # run on to the horizon); alpha = 1 rows: only the first (the next one diverged)
    assert n_hanging + n_still + n_diverging == 40
    assert added == 4 * n_hanging + 6 * n_still + n_diverging
    np.testing.assert_allclose(np.sort(np.unique(data["state"][hanging, 0])),
                               [0.0, 0.6, 1.2, 1.8], atol=1e-6)
    assert (data["state"][~hanging, 0] == 0.0).all()
    drift = np.where(still[:, None], 0.0, [0.6, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(data["next_state"], data["state"] + drift, atol=1e-6)
    np.testing.assert_array_equal(data["terminated"],
                                  np.isclose(data["next_state"][:, 0], 2.4, atol=1e-5))
    np.testing.assert_allclose(data["reward"],
                               task_fn.reward(data["next_state"], data["action"]), rtol=1e-5)
    assert (np.abs(data["action"]) <= 1.0).all() and (np.abs(data["action"]) == 1.0).any()
    policy = learner.agent.policy(torch.as_tensor(data["state"], dtype=torch.float32))
    assert not np.allclose(data["action"], policy.numpy(), atol=1e-3)   # noise was added


def test_fits_wait_for_model_fit_first_and_imagination_for_a_fitted_model():
    learner = Learner(_config(learning_starts=100, model_fit_first=300))
    _fill(learner, 200)                          # enough for TD3 and imagination, not a fit
    assert not learner.between_episodes(200)
    assert learner.stats.model_fits == 0 and learner.stats.imagination_rounds == 0
    _fill(learner, 120, seed=1)
    assert learner.between_episodes(320)
    assert learner.stats.model_fits == 1 and learner.stats.imagination_rounds == 1


def test_every_change_of_the_planning_networks_bumps_the_version():
    """The planner node and the runner reload weights when the version moves."""
    learner = Learner(_config(updates_per_step=3))
    _fill(learner, 350)
    version = learner.stats.version
    assert learner.after_step(350) == 3 and learner.stats.td3_updates == 3
    assert learner.stats.version == version + 1
    assert learner.between_episodes(350)
    assert learner.stats.version == version + 2
    assert not learner.between_episodes(351)     # nothing due: the version stays
    assert learner.stats.version == version + 2


def test_load_payload_without_replay_leaves_the_data_alone():
    """``rthcp evaluate`` loads networks only: D_real stays empty."""
    trained = Learner(_config())
    _fill(trained, 350)
    trained.between_episodes(350)
    payload = trained.checkpoint_payload(350, 3)
    fresh = Learner(_config())
    fresh.load_payload(payload, with_replay=False)
    assert len(fresh.real) == 0
    for a, b in zip(fresh.agent.actor.parameters(), trained.agent.actor.parameters()):
        torch.testing.assert_close(a, b)
    payload["format"] = "something else"
    with pytest.raises(ValueError, match="checkpoint format 'something else'"):
        Learner(_config()).load_payload(payload)


def test_a_recording_fed_learner_keeps_its_schedule_once_the_buffer_is_full():
    """The ROS learner's step is every transition observed: D_real's length stops at its
    capacity, and a schedule stepped by it stopped refitting there (and named every later
    checkpoint alike)."""
    from types import SimpleNamespace
    learner = Learner(_config(learning_starts=100_000, model_fit_first=100,
                              model_fit_every=300, imagination_updates=0), capacity=400)
    rng = np.random.default_rng(0)

    def episode(n):
        return [SimpleNamespace(state=rng.normal(size=4) * 0.1, action=float(rng.uniform(-1, 1)),
                                reward=0.5, next_state=rng.normal(size=4) * 0.1,
                                terminated=False, episode_id=0) for _ in range(n)]

    fits = []
    for _ in range(12):                                  # 1,200 transitions into 400 rows
        if learner.learn_recorded(episode(100), learn=True):
            fits.append(learner.stats.observed_transitions)
    assert len(learner.real) == 400 and learner.stats.observed_transitions == 1200
    assert fits == [100, 400, 700, 1000]
    assert learner.checkpoint_payload(learner.stats.observed_transitions, 12)["meta"]["step"] \
        == 1200
    # refilling only (a resumed learner's learned splits): observed, nothing learned
    assert not learner.learn_recorded(episode(500), learn=False)
    assert learner.stats.observed_transitions == 1700 and learner.stats.model_fits == 4


def test_a_refit_that_goes_non_finite_keeps_the_old_model_and_is_counted():
    """One recorded sample of 1e20 rad/s made the refit's loss NaN: the NaN weights were
    checkpointed, announced and planned with. The fit is refused, the model kept, nothing
    changes (no version bump) and the fit is due again next episode."""
    learner = Learner(_config(learning_starts=100_000, model_fit_first=50,
                              imagination_updates=0), capacity=400)
    _fill(learner, 60)
    learner.fit_model()                                   # a fitted model to keep
    before = {k: v.clone() for k, v in learner.model.state_dict().items()}
    version = learner.stats.version
    state = np.zeros(4)
    learner.observe(state, 0.5, 0.0, np.array([0.0, 0.0, 0.0, 1e20]), False, 99)
    assert learner.between_episodes(100) is False
    assert learner.stats.failed_model_fits == 1 and learner.stats.model_fits == 1
    assert learner.stats.version == version and learner._last_fit_step < 0
    for name, value in learner.model.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0, msg=name)
    payload = learner.checkpoint_payload(100, 1)           # still finite: can be written
    assert payload["meta"]["stats"]["failed_model_fits"] == 1


def test_non_finite_weights_are_never_put_into_a_checkpoint_payload():
    from rthcp_core.validation import InvalidInput
    learner = Learner(_config())
    with torch.no_grad():
        learner.agent.critic1.net[0].weight[0, 0] = float("inf")
    with pytest.raises(InvalidInput, match=r"agent\['critic1'\]\['net.0.weight'\] has 1 "
                                        r"non-finite"):
        learner.checkpoint_payload(1, 0)


def test_load_payload_refuses_another_configuration_and_non_finite_weights_unchanged():
    """A learner resumed a checkpoint of another task or algorithm silently, and died with
    torch's raw RuntimeError on other hidden_sizes (exit 1): ConfigError names each field
    and both values (the learner node exits 2 with it), before anything is loaded."""
    from rthcp_core.config import ConfigError
    from rthcp_core.validation import InvalidInput
    config = _config()
    other = dataclasses.replace(config, algorithm="td3", delay_steps=1,
                                td3=dataclasses.replace(config.td3, hidden_sizes=[64, 64]),
                                task=dataclasses.replace(config.task, max_voltage_v=8.0))
    foreign = Learner(other).checkpoint_payload(10, 1)
    learner = Learner(config)
    actor = {k: v.clone() for k, v in learner.agent.actor.state_dict().items()}
    with pytest.raises(ConfigError, match=r"algorithm = 'td3' there, 'rthcp' here; "
                                          r"task.max_voltage_v = 8.0 there, 4.0 here; "
                                          r"td3.hidden_sizes = \[64, 64\] there, \[32, 32\] here"):
        learner.load_payload(foreign)
    # what may differ: the schedule, learning rates, episode length
    fine = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule,
                                                                    total_steps=9999),
                               task=dataclasses.replace(config.task, episode_steps=300))
    Learner(fine).load_payload(Learner(config).checkpoint_payload(5, 0))
    nan = Learner(config).checkpoint_payload(10, 1)
    nan["agent"]["actor"]["net.0.bias"][3] = float("nan")
    with pytest.raises(InvalidInput, match=r"checkpoint agent\['actor'\]\['net.0.bias'\]"):
        learner.load_payload(nan)
    for name, value in learner.agent.actor.state_dict().items():
        torch.testing.assert_close(value, actor[name], rtol=0, atol=0)
    assert learner.stats.version == 0 and len(learner.real) == 0


def test_a_recorded_transition_beyond_float32_is_refused_alone():
    """A velocity of 1e39 rad/s (finite float64) entered D_real and was inf in every later
    float32 fit: each learn_recorded raised from then on. Now that one transition is
    refused and counted, and the rest of its episode and every later one is learned."""
    from types import SimpleNamespace
    learner = Learner(_config(learning_starts=100_000, model_fit_first=20,
                              model_fit_every=1, imagination_updates=0), capacity=400)
    rng = np.random.default_rng(0)

    def episode(n, bad_at=None):
        rows = []
        for i in range(n):
            nxt = rng.normal(size=4) * 0.1
            if i == bad_at:
                nxt[3] = 1e39
            rows.append(SimpleNamespace(state=rng.normal(size=4) * 0.1, action=0.1, reward=0.5,
                                        next_state=nxt, terminated=False, episode_id=0))
        return rows

    assert learner.learn_recorded(episode(30, bad_at=5), learn=True)
    assert learner.stats.refused_transitions == 1 and len(learner.real) == 29
    assert learner.learn_recorded(episode(30), learn=True)
    assert learner.stats.model_fits == 2 and learner.stats.failed_model_fits == 0
