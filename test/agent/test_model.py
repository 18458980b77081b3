"""The dynamics models: prior-exact when unfitted, lean batched step, APHYNITY fit on twin data."""
import numpy as np
import pytest
import torch

from rthcp_core.agent.model import (HybridModel, MLPModel, episode_windows, fit_model,
                                    fit_normalisers, make_model, multistep_error,
                                    predict_trajectory)
from rthcp_core.config import FurutaParams, ModelConfig, TaskConfig, TwinConfig
from rthcp_core.system.physics import prior_step
from rthcp_core.system.twin import FurutaTwinEnv
from rthcp_core.validation import InvalidInput

TASK = TaskConfig()
PARAMS = FurutaParams()


def _states(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([1.0, 3.0, 5.0, 15.0])
    return (torch.rand(n, 4, generator=g) * 2 - 1) * scale


def _actions(n: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(n, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _perturbed(kind: str, seed: int = 3):
    """A model whose network is not zero, so its step actually depends on the network."""
    model = make_model(ModelConfig(kind=kind), PARAMS, TASK, seed=seed)
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed)
        last = model.net[-1]
        last.weight.copy_(torch.randn(last.weight.shape, generator=g))
        last.bias.copy_(torch.randn(last.bias.shape, generator=g))
        model.output_scale.copy_(torch.tensor([0.01, 0.02, 0.5, 1.0]))
    return model


def _twin_data(n: int, seed: int):
    """Transitions of the default twin (every unmodeled effect on) under smoothed random
    actions (an AR(1) process), so the pendulum swings well away from hanging."""
    env = FurutaTwinEnv(TASK, PARAMS, TwinConfig())
    rng = np.random.default_rng(seed)
    states, actions, next_states, episode = [], [], [], []
    obs, _ = env.reset(seed=seed)
    a, ep = 0.0, 0
    while len(states) < n:
        a = float(np.clip(0.8 * a + 0.36 * rng.normal(), -1.0, 1.0))
        nxt, _, terminated, truncated, _ = env.step(np.array([a], dtype=np.float32))
        states.append(obs)
        actions.append(a)
        next_states.append(nxt)
        episode.append(ep)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
            a, ep = 0.0, ep + 1
    return np.array(states), np.array(actions), np.array(next_states), np.array(episode)


def _windows(data, horizon: int, every: int):
    return episode_windows(*data, horizon=horizon, every=every)


# --------------------------------------------------------------------------- step

def test_unfitted_hybrid_is_exactly_the_prior():
    model = make_model(ModelConfig(kind="hybrid", prior_substeps=3), PARAMS, TASK, seed=0)
    assert isinstance(model, HybridModel)
    state, action = _states(64), _actions(64)
    with torch.inference_mode():
        predicted = model.step(state, action)
    expected = prior_step(state, TASK.max_voltage_v * action, PARAMS, TASK.period_s, 3)
    assert torch.equal(predicted, expected)


def test_unfitted_mlp_predicts_no_change():
    model = make_model(ModelConfig(kind="mlp"), PARAMS, TASK, seed=0)
    assert isinstance(model, MLPModel)
    state = _states(16)
    assert torch.equal(model.step(state, _actions(16)), state)


@pytest.mark.parametrize("kind", ["hybrid", "mlp"])
def test_step_shapes_and_forward(kind):
    model = _perturbed(kind)
    state, action = _states(500), _actions(500)
    with torch.inference_mode():
        out = model.step(state, action)
        assert out.shape == (500, 4) and out.dtype == torch.float32
        assert torch.equal(model(state, action), out)                 # forward = step
        assert torch.equal(model.step(state, action[:, None]), out)   # (B, 1) actions too
        assert model.step(state[0], action[0]).shape == (4,)


@pytest.mark.parametrize("kind", ["hybrid", "mlp"])
def test_batch_equals_per_sample(kind):
    model = _perturbed(kind)
    state, action = _states(32), _actions(32)
    with torch.inference_mode():
        batched = model.step(state, action)
        single = torch.stack([model.step(state[i], action[i]) for i in range(32)])
    torch.testing.assert_close(batched, single, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["hybrid", "mlp"])
def test_columns_are_the_rows_transposed(kind):
    """The planner's layout (dim=0, states [4, n]) is the same model, not a second one."""
    model = _perturbed(kind)
    state, action = _states(64), _actions(64) * 1.5          # some beyond saturation
    with torch.inference_mode():
        rows = model.step(state, action)
        columns = model.step(state.t().contiguous(), action, dim=0)
    assert columns.shape == (4, 64)
    torch.testing.assert_close(columns.t(), rows, rtol=1e-5, atol=1e-5)


def test_actions_saturate_like_the_motor():
    model = _perturbed("hybrid")
    state = _states(8)
    torch.testing.assert_close(model.step(state, torch.full((8,), 3.0)),
                               model.step(state, torch.ones(8)))


def test_checkpoint_carries_the_normalisers():
    model = _perturbed("hybrid")
    restored = make_model(ModelConfig(kind="hybrid"), PARAMS, TASK, seed=99)
    restored.load_state_dict(model.state_dict())
    assert "output_scale" in model.state_dict()
    state, action = _states(8), _actions(8)
    assert torch.equal(restored.step(state, action), model.step(state, action))


def test_make_model_refuses_unknown_kind():
    cfg = ModelConfig()
    cfg.kind = "gru"   # bypasses ModelConfig validation on purpose
    with pytest.raises(InvalidInput, match="gru"):
        make_model(cfg, PARAMS, TASK)


# --------------------------------------------------------------------------- fitting

@pytest.fixture(scope="module")
def twin_train():
    return _twin_data(6000, seed=0)


@pytest.fixture(scope="module")
def twin_test():
    return _windows(_twin_data(2000, seed=1), horizon=25, every=10)


def test_residual_fit_beats_the_prior_on_the_twin(twin_train, twin_test):
    """The headline property: learning the residual reduces open-loop prediction error."""
    states, actions, next_states, episode = twin_train
    truth, acts = twin_test
    cfg = ModelConfig(kind="hybrid")
    prior = make_model(cfg, PARAMS, TASK, seed=0)
    hybrid = make_model(cfg, PARAMS, TASK, seed=0)
    losses = fit_model(hybrid, states, actions, next_states, cfg, episode_id=episode,
                       generator=torch.Generator().manual_seed(0))
    assert losses["pred_loss_last"] < 0.7 * losses["pred_loss_first"]
    assert losses["aphynity_lambda"] > cfg.aphynity_lambda0      # the constraint weight grew
    prior_error = multistep_error(prior, truth, acts)
    hybrid_error = multistep_error(hybrid, truth, acts)
    assert prior_error.shape == hybrid_error.shape == (25,)
    for k in (1, 5, 10, 25):
        assert hybrid_error[k - 1] < 0.8 * prior_error[k - 1], (k, hybrid_error, prior_error)
    assert hybrid_error[24] < 0.5 * prior_error[24]


def test_fit_is_deterministic_under_a_seed(twin_train):
    states, actions, next_states, episode = (x[:1500] for x in twin_train)
    cfg = ModelConfig(kind="hybrid", max_fit_steps=40)

    def fitted(seed):
        model = make_model(cfg, PARAMS, TASK, seed=0)
        losses = fit_model(model, states, actions, next_states, cfg, episode_id=episode,
                           generator=torch.Generator().manual_seed(seed))
        return model, losses

    (a, la), (b, lb), (c, _) = fitted(5), fitted(5), fitted(6)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    np.testing.assert_array_equal(la["pred_loss_history"], lb["pred_loss_history"])
    assert not torch.equal(a.net[0].weight, c.net[0].weight)      # the generator matters


@pytest.mark.parametrize("name", ["states", "actions", "next_states"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_fit_refuses_non_finite_data(name, bad):
    data = {"states": _states(20).numpy(), "actions": _actions(20).numpy(),
            "next_states": _states(20, seed=5).numpy()}
    data[name] = data[name].copy()
    data[name][3] = bad
    model = make_model(ModelConfig(), PARAMS, TASK, seed=0)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(InvalidInput, match=name):
        fit_model(model, data["states"], data["actions"], data["next_states"], ModelConfig())
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), f"{key} changed by a refused fit"


def test_fit_refuses_mismatched_shapes():
    model = make_model(ModelConfig(), PARAMS, TASK, seed=0)
    with pytest.raises(InvalidInput, match="actions"):
        fit_model(model, _states(20), _actions(19), _states(20), ModelConfig())
    with pytest.raises(InvalidInput, match="states"):
        fit_model(model, _states(20)[:, :3], _actions(20), _states(20), ModelConfig())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(InvalidInput, match="episode_id"):
        fit_model(model, _states(20), _actions(20), _states(20), ModelConfig(),
                  episode_id=np.zeros(7))
    with pytest.raises(InvalidInput, match="episode_start"):
        fit_model(model, _states(20), _actions(20), _states(20), ModelConfig(),
                  episode_start=np.zeros(21, dtype=bool))
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), f"{key} changed by a refused fit"


def _chained_episodes(lengths, seed=0):
    """Exactly chained prior transitions, episode after episode (resets break the chain)."""
    model = make_model(ModelConfig(), PARAMS, TASK, seed=0)
    states, actions, ids = [], [], []
    for ep, length in enumerate(lengths):
        acts = _actions(length, seed=seed + ep)
        traj = predict_trajectory(model, _states(1, seed=seed + ep)[0] * 0.1, acts)
        states.append(traj)
        actions.append(acts)
        ids += [ep] * length
    next_states = torch.cat([t[1:] for t in states])
    return torch.cat([t[:-1] for t in states]), torch.cat(actions), next_states, np.array(ids)


def test_rollout_windows_never_cross_an_episode_boundary():
    states, actions, next_states, ids = _chained_episodes([10, 2, 10])
    cfg = ModelConfig(rollout_steps=3, max_fit_steps=2)
    starts = np.r_[True, ids[1:] != ids[:-1]]
    expected = (10 - 2) + 0 + (10 - 2)
    for info in ({"episode_id": ids}, {"episode_start": starts}, {}):   # {}: chain detection
        model = make_model(cfg, PARAMS, TASK, seed=0)
        losses = fit_model(model, states, actions, next_states, cfg, **info)
        assert losses["windows"] == expected, info
    # One id for everything would stitch across the resets: more windows.
    model = make_model(cfg, PARAMS, TASK, seed=0)
    losses = fit_model(model, states, actions, next_states, cfg, episode_id=np.zeros(22))
    assert losses["windows"] == 22 - 2


def test_refitting_normalisers_keeps_the_predictions():
    """A warm-started refit rescales the last layer, so it starts where the last fit ended."""
    model = _perturbed("hybrid")
    state, action = _states(64), _actions(64)
    before = model.step(state, action).detach()
    other = _states(200, seed=11)
    fit_normalisers(model, other, _actions(200, seed=12), other + 0.3 * _states(200, seed=13))
    assert not torch.allclose(model.output_scale, torch.tensor([0.01, 0.02, 0.5, 1.0]))
    torch.testing.assert_close(model.step(state, action).detach(), before,
                               rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- evaluation

def test_multistep_error_is_zero_on_the_models_own_rollout_and_wraps_angles():
    model = _perturbed("hybrid")
    acts = _actions(12)
    truth = predict_trajectory(model, _states(1)[0] * 0.2, acts)
    assert truth.shape == (13, 4)
    np.testing.assert_allclose(multistep_error(model, truth, acts), 0.0, atol=1e-6)
    shifted = truth.clone()
    shifted[1:, 1] += 2 * np.pi          # a full turn off: the same pendulum position
    np.testing.assert_allclose(multistep_error(model, shifted, acts), 0.0, atol=1e-5)
    shifted[1:, 1] += 0.1
    np.testing.assert_allclose(multistep_error(model, shifted, acts), 0.1 / np.sqrt(2),
                               rtol=1e-3)


def test_multistep_error_batched_matches_single():
    model = _perturbed("mlp")
    acts = torch.stack([_actions(6, seed=s) for s in range(3)])
    truth = torch.stack([predict_trajectory(_perturbed("hybrid", seed=s), _states(1, s)[0] * 0.3,
                                            acts[s]) for s in range(3)])
    batched = multistep_error(model, truth, acts, components=(0, 1, 2, 3))
    singles = np.stack([multistep_error(model, truth[s], acts[s], components=(0, 1, 2, 3))
                        for s in range(3)])
    np.testing.assert_allclose(batched, np.sqrt((singles ** 2).mean(0)), rtol=1e-5)
    assert batched.shape == (6,) and (batched > 0).all()


# --------------------------------------------------------------------------- fit details

def test_first_fit_loss_is_the_exact_multistep_loss_of_the_starting_model():
    """One full-batch step: its prediction loss is the masked K-step open-loop error of the
    model as it was (exact prior, actions saturated, errors / output_scale) over windows
    that stay in their episode; the fit's first-order prior must agree with it."""
    states, actions, next_states, ids = _chained_episodes([12, 3, 9], seed=4)
    actions = actions * 1.6                      # some beyond [-1, 1]: the motor saturates
    model = _perturbed("hybrid", seed=2)
    reference = _perturbed("hybrid", seed=2)
    fit_normalisers(reference, states, actions, next_states)   # fit_model does this first
    k_steps = 3
    cfg = ModelConfig(rollout_steps=k_steps, max_fit_steps=1, batch_size=1024,
                      learning_rate=1e-9)
    losses = fit_model(model, states, actions, next_states, cfg, episode_id=ids)
    scale = reference.output_scale
    total, count = 0.0, 0
    with torch.inference_mode():
        for i in range(len(states)):
            state = states[i]
            for k in range(k_steps):
                if i + k >= len(states) or ids[i + k] != ids[i]:
                    break
                state = reference.step(state, actions[i + k])
                total += float((((state - next_states[i + k]) / scale) ** 2).mean())
                count += 1
    assert losses["pred_loss_history"][0] == pytest.approx(total / count, rel=0.02)
    assert total / count > 1.0                    # the perturbed residual is far from zero


def test_fit_on_data_the_prior_explains_exactly_stays_finite():
    """Exact prior data: the residual target is zero, so output_scale sits at its floor
    instead of dividing by zero, and the fitted model is still the prior."""
    from rthcp_core.agent.model import MIN_OUTPUT_SCALE
    states, actions, next_states, ids = _chained_episodes([20, 20])
    model = make_model(ModelConfig(), PARAMS, TASK, seed=0)
    losses = fit_model(model, states, actions, next_states,
                       ModelConfig(max_fit_steps=5), episode_id=ids)
    assert losses["output_scale"] == pytest.approx([MIN_OUTPUT_SCALE] * 4)
    assert np.isfinite(losses["pred_loss_history"]).all()
    with torch.inference_mode():
        torch.testing.assert_close(model.step(states, actions), next_states,
                                   atol=1e-3, rtol=0.0)


def test_the_aphynity_penalty_shrinks_the_residual_when_the_prediction_weight_is_zero(
        twin_train):
    """lambda0 = tau = 0 leaves only ||F_a||^2: the fit must pull the residual to zero."""
    states, actions, next_states, episode = (x[:1000] for x in twin_train)
    model = _perturbed("hybrid", seed=7)
    probe = _perturbed("hybrid", seed=7)
    fit_normalisers(probe, *(torch.as_tensor(x, dtype=torch.float32)
                             for x in (states, actions, next_states)))
    with torch.no_grad():
        start_norm = float(probe.network_output(
            torch.as_tensor(states, dtype=torch.float32),
            torch.as_tensor(actions, dtype=torch.float32)).square().mean())
    cfg = ModelConfig(max_fit_steps=150, aphynity_lambda0=0.0, aphynity_tau=0.0,
                      learning_rate=3e-3)
    losses = fit_model(model, states, actions, next_states, cfg, episode_id=episode,
                       generator=torch.Generator().manual_seed(0))
    assert start_norm > 0.1
    assert losses["residual_norm_last"] < 0.1 * start_norm


def test_episode_windows_stay_inside_one_episode_and_use_every_full_window():
    ids = np.array([0, 0, 0, 1, 1, 1, 1])
    states = np.arange(7.0)[:, None] * np.ones(4)
    next_states, actions = states + 0.5, np.arange(7.0) / 10
    truth, acts = episode_windows(states, actions, next_states, ids, horizon=3, every=1)
    # windows start at rows 0, 3 and 4; rows 1, 2 would run into episode 1
    np.testing.assert_array_equal(truth[:, 0, 0], [0.0, 3.0, 4.0])
    np.testing.assert_array_equal(truth[2, 1:, 0], [4.5, 5.5, 6.5])
    np.testing.assert_array_equal(acts, [[0.0, 0.1, 0.2], [0.3, 0.4, 0.5], [0.4, 0.5, 0.6]])
    with pytest.raises(InvalidInput, match="no 4-step window"):
        episode_windows(states[:5], actions[:5], next_states[:5], ids[:5], horizon=4, every=1)


@pytest.mark.parametrize("start, acts, name", [
    ([0.0, float("nan"), 0.0, 0.0], [0.1, 0.2], "start_state"),
    ([0.0, 0.0, 0.0, 0.0], [0.1, float("inf")], "actions"),
])
def test_predict_trajectory_refuses_non_finite_input(start, acts, name):
    with pytest.raises(InvalidInput, match=name):
        predict_trajectory(make_model(ModelConfig(), PARAMS, TASK, seed=0), start, acts)


def test_make_model_seed_fixes_the_initialisation():
    a, b, c = (make_model(ModelConfig(), PARAMS, TASK, seed=s) for s in (3, 3, 4))
    assert torch.equal(a.net[0].weight, b.net[0].weight)
    assert not torch.equal(a.net[0].weight, c.net[0].weight)


@pytest.mark.parametrize("kind", ["hybrid", "mlp"])
def test_a_fit_whose_loss_goes_non_finite_is_refused_and_leaves_the_model_as_it_was(kind):
    """One recorded alpha_dot of 1e20 rad/s (finite in float32) made the loss NaN; the
    optimiser stepped on it and every weight became NaN, which was checkpointed and planned
    with. The fit is refused before that step and the weights from before it come back."""
    from rthcp_core.agent.model import FitDiverged
    model = _perturbed(kind)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    states, actions = _states(64).numpy(), _actions(64).numpy()
    next_states = states + 0.01
    next_states[5, 3] = 1e20
    with pytest.raises(FitDiverged, match=r"model fit step \d+ of 5: loss = nan"):
        fit_model(model, states, actions, next_states,
                  ModelConfig(kind=kind, max_fit_steps=5, batch_size=16),
                  generator=torch.Generator().manual_seed(0))
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0, msg=name)
    next_states[5, 3] = 0.0                      # the same model then fits as usual
    result = fit_model(model, states, actions, next_states,
                       ModelConfig(kind=kind, max_fit_steps=5, batch_size=16),
                       generator=torch.Generator().manual_seed(0))
    assert np.isfinite(result["pred_loss_last"])


def test_a_fit_that_ends_with_non_finite_weights_is_refused_and_restored(monkeypatch):
    """Every loss finite, but the last Adam step overflows a weight: the check after the fit
    (not the per-step loss check) must refuse it and bring the weights from before back."""
    from rthcp_core.agent.model import FitDiverged
    model = _perturbed("hybrid")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    steps_taken = []
    real_step = torch.optim.Adam.step

    def step(self, *args, **kwargs):
        out = real_step(self, *args, **kwargs)
        steps_taken.append(1)
        if len(steps_taken) == 3:                # the last of max_fit_steps = 3
            with torch.no_grad():
                self.param_groups[0]["params"][0].view(-1)[0] = float("inf")
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    states, actions = _states(64).numpy(), _actions(64).numpy()
    with pytest.raises(FitDiverged, match=r"not finite after 3 steps"):
        fit_model(model, states, actions, states + 0.01,
                  ModelConfig(max_fit_steps=3, batch_size=16),
                  generator=torch.Generator().manual_seed(0))
    assert len(steps_taken) == 3
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0, msg=name)
