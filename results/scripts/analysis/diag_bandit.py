"""Session 20 check (CPU): a bandit through the real `learner.update` (tiny widths, 6-d actions): reward
1 - mean((a - a*)^2) whatever the (fixed, random) images; the deterministic action should approach a*.
usage: PYTHONPATH=. python results/scripts/analysis/diag_bandit.py [ACTION_DIM (6)] [REWARD_SCALE (1)] (~8 min on 2 cores)"""
import sys, numpy as np, jax, jax.numpy as jnp
sys.path.insert(0, "tests")
from conftest import tiny_config
from ambs_jax import learner
A = int(sys.argv[1]) if len(sys.argv) > 1 else 6
scale = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
rng = np.random.default_rng(0)
astar = np.linspace(-0.6, 0.6, A).astype(np.float32)
N, B = 2048, 64
obs = rng.integers(0, 256, (N, 84, 84, 9), dtype=np.uint8)
acts = rng.uniform(-1, 1, (N, A)).astype(np.float32)
rew = (scale * (1 - np.mean((acts - astar) ** 2, -1))).astype(np.float32)
s = learner.create(tiny_config(), (84, 84, 9), A, jax.random.PRNGKey(0))
for it in range(1001):
    idx = rng.integers(0, N, B)
    b = learner.Batch(obs=jnp.asarray(obs[idx]), action=jnp.asarray(acts[idx]), reward=jnp.asarray(rew[idx]),
                      next_obs=jnp.asarray(obs[rng.integers(0, N, B)]))
    s, m = learner.update(s, b, jnp.int32(it))
    if it % 500 == 0:
        a = np.asarray(learner.act(s, jnp.asarray(obs[:8]), jax.random.PRNGKey(1), deterministic=True))
        print(it, "err", float(np.abs(a - astar).mean()), "entropy", float(m["entropy"]), "alpha", float(m["alpha"]), "q", float(m["q1"]))
