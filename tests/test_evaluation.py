"""BC/FBC's and CQL's evaluation loops: batched equals one env at a time, episode i is seeded
seed + i, and exactly the first n episodes started are counted (DT's has the same tests in test_dt)."""

import bc
import cql
import numpy as np
import pytest
import torch

import common


def make_policy(module, data, seed=0):
    torch.manual_seed(seed)
    space = data.make_env().action_space
    mean, std = data.observations.mean(0), data.observations.std(0) + 1e-3
    if module is bc:
        return bc.Actor(data.obs_dim, data.act_dim, 32, 2, mean, std, space.low, space.high)
    return cql.Actor(data.obs_dim, data.act_dim, (32, 32), mean, std, space.low, space.high)


def one_episode(module, actor, data, seed):
    """The episode seeded `seed`, played alone with the policy's deterministic action."""
    env, ret, done = data.make_env(), 0.0, False
    obs, _ = env.reset(seed=seed)
    while not done:
        with torch.no_grad():
            x = torch.as_tensor(obs[None], dtype=torch.float32)
            action = (actor(x) if module is bc else actor.act(x))[0].numpy()
        obs, reward, terminated, truncated, _ = env.step(action)
        ret, done = ret + reward, terminated or truncated
    return ret


@pytest.mark.parametrize("module", [bc, cql])
def test_batched_evaluation_is_the_episodes_seeded_seed_plus_i(module, d4rl_file):
    data = common.load_dataset(str(d4rl_file))
    actor = make_policy(module, data)
    alone = [one_episode(module, actor, data, 7 + i) for i in range(5)]
    for num_envs in (1, 3, 5):  # 3: a first round of 3 and a second of 2 (only the first 5 started count)
        returns, scores = module.evaluate(
            actor, data.make_envs(num_envs, 0), data, 5, seed=7, device=torch.device("cpu")
        )
        assert len(returns) == 5
        np.testing.assert_allclose(returns, alone, rtol=1e-5)
        np.testing.assert_allclose(scores, common.normalized_score(data.env_id, returns))
    assert len(set(np.round(alone, 3))) > 1  # the seeds make different episodes
