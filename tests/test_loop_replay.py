"""What the host training loop stores in the device replay versus what the environment produced.

The replay is tested against a naive buffer (test_replay.py) and the env wrappers against raw dm-control
(test_envs.py); this file tests the LOOP's use of them. The real `training.train` runs a short synthetic-task run
while every `SyntheticEnv.reset` / `step` is recorded (obs stack before, the action the env received, the summed
reward, the obs stack after, done) and so is every policy call (the obs the policy saw, the action it returned).
The run's final checkpoint holds the replay; every valid index is gathered and must equal the recorded env
transition of the same position (uint8 stacks byte-equal, action and reward to float32), including the last step
of each episode (next obs = that step's real final stack, not the next episode's reset stack), the first steps of
an episode (the reset frame repeated, never frames of the previous episode) and, in a full ring, the transitions
left after wrap-around. Uniform samples must each be one recorded transition, and there are as many distinct valid
transitions as the loop stepped. Also: two seeds in one process (each seed's buffer holds only its own env's
transitions), two worlds per seed (the replay's stride), and a stop + resume from a checkpoint with the replay.

Episodes are 7 agent steps (not a divisor of the run) so a run ends mid-episode, and the seed phase ends
mid-episode too (random actions, then the policy's within one episode).
"""
from __future__ import annotations

import json
from collections import defaultdict

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ambs_jax import replay, rundir, steps, training
from ambs_jax.config import RunConfig
from ambs_jax.envs import pool as env_pool
from ambs_jax.envs.synthetic import SyntheticEnv
from tests.conftest import restore_latest, state_template, tiny_config

# one xdist worker runs this module: its runs share in-process compilations (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("loop_replay")

EP = 7  # agent steps per episode
K = 3  # frame stack
AR = 2  # the synthetic task's action repeat
FRAME = (84, 84, 3)
ACTION_DIM = 6


def cfg_for(tmp_path, **kw) -> RunConfig:
    # the tiny learner of test_training / test_multiseed; few updates (catch-up 2), no periodic eval/checkpoint
    base = dict(task="synthetic", seed=0, env_steps=AR * 31, seed_steps=10, catchup_updates=2, batch_size=8,
                eval_every=0, eval_episodes=1, checkpoint_every=0, log_dir=str(tmp_path), run_name="r",
                episode_agent_steps=EP, video=False, learner=tiny_config())
    base.update(kw)
    return RunConfig(**base)


class Recorder:
    """Logs every SyntheticEnv transition (by env seed) and every exploration-policy call of the loop."""

    def __init__(self, monkeypatch):
        self.trans = defaultdict(list)  # env seed -> [dict(obs, action, reward, next_obs, done, episode, t)]
        self.resets = defaultdict(int)  # env seed -> resets so far (= the episode index of the next episode)
        self.policy = []  # (agent step, obs (N, ...) the policy saw, actions (N, ...) it returned)
        rec = self
        real_reset, real_step = SyntheticEnv.reset, SyntheticEnv.step

        def reset(env):
            obs = real_reset(env)
            env._rec = dict(obs=np.array(obs, copy=True), episode=rec.resets[env.seed], t=0)
            rec.resets[env.seed] += 1
            return obs

        def step(env, action):
            cur = env._rec
            a = np.array(action, copy=True)  # what the env received (it clips a copy; the replay stores this)
            obs, r, d = real_step(env, action)
            nxt = np.array(obs, copy=True)
            rec.trans[env.seed].append(dict(obs=cur["obs"], action=a, reward=r, next_obs=nxt, done=bool(d),
                                            episode=cur["episode"], t=cur["t"]))
            env._rec = dict(obs=nxt, episode=cur["episode"], t=cur["t"] + 1)
            return obs, r, d

        monkeypatch.setattr(SyntheticEnv, "reset", reset)
        monkeypatch.setattr(SyntheticEnv, "step", step)
        # make_act_fns returns these module globals (one device), looked up when train() starts
        for name in ("explore", "explore_worlds"):
            real = getattr(steps, name)

            def wrapped(states, obs, keys, step, _real=real):
                a = _real(states, obs, keys, step)
                rec.policy.append((int(step), np.array(obs, copy=True), np.array(a, copy=True)))
                return a

            monkeypatch.setattr(steps, name, wrapped)


def restore_replay(run_dir, stride: int = 1):
    """(replay buffer, loop dict) of the run's latest checkpoint."""
    cap = json.loads((run_dir / "config.json").read_text())["replay_capacity"]
    cfg = rundir.load_run_config(run_dir)
    state_like = jax.eval_shape(lambda: state_template(cfg.learner, FRAME[:2] + (3 * K,), ACTION_DIM))
    buf_like = jax.eval_shape(lambda: replay.init(cap, FRAME, ACTION_DIM, EP, frame_stack=K, stride=stride,
                                                  check_memory=False))
    _, _, loop, buf = restore_latest(run_dir, state_like, buf_like)
    assert buf is not None, f"{run_dir}: the final checkpoint holds no replay"
    return buf, loop


def key_of(obs, action, reward, next_obs) -> bytes:
    """A transition's identity: its bytes, action and reward as float32."""
    return (np.asarray(obs, np.uint8).tobytes() + np.asarray(action, np.float32).tobytes()
            + np.float32(reward).tobytes() + np.asarray(next_obs, np.uint8).tobytes())


def where_else(stack, logs, field):
    """Which recorded (world, env step)'s `field` equals `stack`: names an off-by-one in a failure message."""
    hits = [(w, i) for w, log in enumerate(logs) for i, tr in enumerate(log) if np.array_equal(tr[field], stack)]
    if not hits:
        return f"it equals no recorded {field}"
    return f"it equals the recorded {field} of (world, env step) {hits[:4]}"


def assert_stack(got, want, what, logs):
    if np.array_equal(got, want):
        return
    frames = [f for f in range(K) if not np.array_equal(got[..., 3 * f:3 * f + 3], want[..., 3 * f:3 * f + 3])]
    alt = where_else(got, logs, "obs") + "; " + where_else(got, logs, "next_obs")
    raise AssertionError(f"{what}: stored stack differs from the env's in frames {frames} (0 = oldest), "
                         f"{int(np.sum(got != want))} bytes; {alt}")


def check_env_log(logs, label):
    """The loop drove each env as an episode stream: a reset after every done and nowhere else."""
    for w, log in enumerate(logs):
        assert log, f"{label}: world {w} was never stepped"
        for i, tr in enumerate(log):
            starts = i == 0 or log[i - 1]["done"]
            assert (tr["t"] == 0) == starts, f"{label}: world {w} env step {i}: reset without a done, or none after one"
            if not starts:
                assert np.array_equal(tr["obs"], log[i - 1]["next_obs"]), f"{label}: world {w} env step {i}"
            assert tr["done"] == (tr["t"] == EP - 1), f"{label}: world {w} env step {i}: done at t={tr['t']}"


def check_replay(buf, logs, label, policy=None, seed_index=0, learn_from=None, sample_batch=256):
    """Every valid index of `buf` (stride len(logs)) equals the recorded transition of that position: index g is
    world g % W's env step g // W. Returns the set of the buffer's transition keys."""
    W = len(logs)
    L = len(logs[0])
    check_env_log(logs, label)
    assert all(len(log) == L for log in logs), f"{label}: worlds stepped {[len(x) for x in logs]} times"
    assert buf.stride == W and buf.frame_stack == K, label
    count, cap = int(buf.count), buf.capacity
    assert count == W * L, f"{label}: the replay counts {count} transitions, the loop stepped {W} x {L}"
    n_episodes = max(tr["episode"] for tr in logs[0]) + 1
    assert int(buf.episodes) == W * n_episodes, (
        f"{label}: the replay started {int(buf.episodes)} episodes, the envs {W} x {n_episodes}")
    lo, hi = (int(x) for x in replay.sample_range(buf))
    want_lo = 0 if count <= cap else count - cap + K * W
    assert (lo, hi) == (want_lo, count), f"{label}: valid range [{lo}, {hi}), expected [{want_lo}, {count})"

    idx = np.arange(lo, hi)
    batch = jax.device_get(replay.gather(buf, jnp.asarray(idx, jnp.int32)))
    chex.assert_shape([batch.obs, batch.next_obs], (len(idx),) + FRAME[:2] + (3 * K,))
    chex.assert_type([batch.obs, batch.next_obs], jnp.uint8)
    chex.assert_type([batch.action, batch.reward], jnp.float32)
    ep_id, t_id = np.asarray(buf.episode)[idx % cap], np.asarray(buf.t)[idx % cap]
    stored, boundaries, starts = set(), 0, 0
    for row, g in enumerate(idx):
        i, w = divmod(int(g), W)
        tr = logs[w][i]
        what = (f"{label}: replay index {g} (slot {g % cap}) = world {w} env step {i} (episode {tr['episode']}, "
                f"t {tr['t']}{', its last step' if tr['done'] else ''})")
        assert_stack(batch.obs[row], tr["obs"], what + " obs", logs)
        assert_stack(batch.next_obs[row], tr["next_obs"], what + " next_obs", logs)
        np.testing.assert_array_equal(batch.action[row], tr["action"].astype(np.float32), err_msg=what + " action")
        assert batch.reward[row] == np.float32(tr["reward"]), (
            f"{what} reward: stored {batch.reward[row]!r}, env {np.float32(tr['reward'])!r}; rewards of that world's "
            f"neighbours {[np.float32(x['reward']) for x in logs[w][max(0, i - 1):i + 2]]}")
        assert (ep_id[row], t_id[row]) == (tr["episode"] * W + w, tr["t"]), (
            f"{what}: stored (episode id, t) = ({ep_id[row]}, {t_id[row]})")
        if tr["done"]:
            boundaries += 1
            if i + 1 < L:  # the test can tell a final stack from the next episode's reset stack
                assert not np.array_equal(tr["next_obs"], logs[w][i + 1]["obs"]), what
        if tr["t"] == 0 and tr["episode"] > 0:
            starts += 1
        stored.add(key_of(batch.obs[row], batch.action[row], batch.reward[row], batch.next_obs[row]))
    assert boundaries >= 1 and starts >= 1, f"{label}: no episode end / start among the valid transitions"
    assert len(stored) == hi - lo, f"{label}: {hi - lo} valid indices hold only {len(stored)} distinct transitions"

    # uniform draws (the update's own sampler) are each one of those recorded transitions
    recorded = {key_of(tr["obs"], tr["action"], tr["reward"], tr["next_obs"]): (w, i)
                for w, log in enumerate(logs) for i, tr in enumerate(log)}
    s = jax.device_get(replay.sample_jit(buf, jax.random.PRNGKey(7), batch_size=sample_batch))
    drawn = set()
    for j in range(sample_batch):
        hit = recorded.get(key_of(s.obs[j], s.action[j], s.reward[j], s.next_obs[j]))
        assert hit is not None, f"{label}: sample {j} (action {s.action[j]}, reward {s.reward[j]}) is no env transition"
        assert lo <= hit[1] * W + hit[0] < hi, f"{label}: sample {j} is transition {hit}, outside the valid range"
        drawn.add(hit)
    assert len(drawn) > min(hi - lo, sample_batch) // 3, f"{label}: only {len(drawn)} distinct samples"

    if policy is not None:  # the policy acted on the stack the replay pairs with the action it returned
        steps = [p[0] for p in policy]
        assert steps == list(range(learn_from, L)), f"{label}: the policy acted at agent steps {steps}"
        for step, obs, action in policy:
            for w in range(W):
                tr = logs[w][step]
                o = obs[seed_index] if W == 1 else obs[seed_index, w]
                a = action[seed_index] if W == 1 else action[seed_index, w]
                assert np.array_equal(o, tr["obs"]), f"{label}: agent step {step} world {w}: the policy saw another obs"
                np.testing.assert_array_equal(a, tr["action"], err_msg=f"{label}: agent step {step} world {w} action")
    return stored


def test_one_seed_replay_holds_exactly_the_env_transitions(tmp_path, monkeypatch):
    rec = Recorder(monkeypatch)
    cfg = cfg_for(tmp_path)
    d = training.train(cfg, progress=False, quiet=True)
    buf, loop = restore_replay(d)
    assert loop["agent_step"] == 31
    log = rec.trans[0]
    assert len(log) == 31 and log[-1]["t"] == 31 % EP - 1  # 4 episodes and 3 steps of a 5th
    assert json.loads((d / "config.json").read_text())["replay_capacity"] == 32  # no wrap: every transition
    check_replay(buf, [log], "1 seed", policy=rec.policy, learn_from=10)


def test_two_seeds_each_replay_holds_its_own_env_only(tmp_path, monkeypatch):
    """Also a full ring: capacity 16 of 31 transitions, so the valid ones start after wrap-around."""
    rec = Recorder(monkeypatch)
    cfg = cfg_for(tmp_path, capacity=16)
    dirs = training.train(cfg, seeds=[0, 1], progress=False, quiet=True)
    assert len(dirs) == 2
    assert not np.array_equal(rec.trans[0][0]["obs"], rec.trans[1][0]["obs"])  # the envs differ
    keys = []
    for k, (s, d) in enumerate(zip((0, 1), dirs)):
        buf, _ = restore_replay(d)
        assert buf.capacity == 16
        keys.append(check_replay(buf, [rec.trans[s]], f"seed {s} of 2", policy=rec.policy, seed_index=k,
                                 learn_from=10))
    assert not keys[0] & keys[1], "the two seeds' buffers share transitions"


def test_two_worlds_per_seed(tmp_path, monkeypatch):
    rec = Recorder(monkeypatch)
    cfg = cfg_for(tmp_path, worlds_per_seed=2, env_steps=AR * 2 * 24, seed_steps=20)
    d = training.train(cfg, progress=False, quiet=True)
    buf, _ = restore_replay(d, stride=2)
    logs = [rec.trans[env_pool.world_seed(0, w)] for w in range(2)]
    assert [len(x) for x in logs] == [24, 24]
    assert not np.array_equal(logs[0][0]["obs"], logs[1][0]["obs"])
    check_replay(buf, logs, "2 worlds", policy=rec.policy, learn_from=10)


def test_stop_and_resume_keeps_the_replay_aligned(tmp_path, monkeypatch):
    """Stopped after 3 episodes (checkpoint with the replay), resumed to the end: the restored buffer goes on."""
    rec = Recorder(monkeypatch)
    cfg = cfg_for(tmp_path)
    d = training.train(cfg, progress=False, quiet=True, stop_after=AR * 3 * EP)
    assert len(rec.trans[0]) == 3 * EP
    training.train(cfg, resume=d, progress=False, quiet=True)
    buf, _ = restore_replay(d)
    check_replay(buf, [rec.trans[0]], "stop + resume", policy=rec.policy, learn_from=10)
