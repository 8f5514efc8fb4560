"""Cross-check ONE (and three) AMBS updates of ambs_jax against the authors' released PyTorch code.

Diagnostic only. The released code (github jianda-chen/AMBS @ 853b545) is NOT part of this repository: extract it
to /tmp/ambs_ref first and run this script with a Python that has torch (CPU) next to jax:

    git --git-dir=<mirror of jianda-chen/AMBS> archive HEAD | tar x -C /tmp/ambs_ref
    python3 -m venv --system-site-packages /tmp/xvenv && /tmp/xvenv/bin/pip install torch==2.13.0+cpu
    JAX_PLATFORMS=cpu /tmp/xvenv/bin/python results/scripts/analysis/xcheck_released.py [--ref /tmp/ambs_ref] [--batch 8]

What it does
  * builds our TrainState (LearnerConfig() = official AMBS), PERTURBS every parameter (conv kernels get all 9 taps,
    LayerNorm scale/bias non-trivial, eta = (0.3, -0.2), target nets != online nets, alpha = 0.07) so that no bug
    can hide behind the symmetric initialisation, and ports it into the released AMBSRatioAgent (run_local.sh's
    arguments: probabilistic model, 1024 hidden, 100-d embedding, sep_rew_dyn, adaptive_ratio, deep_metric);
  * feeds both the same uint8 batch; every random draw of ours (the four crops, the policy noise of the target,
    the permutation, the model-sample noise, the actor's noise) is injected into the released code:
    its augmentation `aug_trans` returns our crops, torch.randn_like returns our normals, np.random.permutation
    returns our permutation;
  * compares piecewise (encoder forward, critic target/loss/gradients, representation-loss terms, model loss,
    reward-decoder loss, actor/alpha losses and gradients) and then every parameter after 1 and 3 full updates.
Stubbed imports (irrelevant to the computation compared): `kornia` (only builds the crop, which is replaced by
ours) and `gym` (only used by utils.FrameStack).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import types

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from ambs_jax import learner, losses  # noqa: E402
from ambs_jax.config import LearnerConfig  # noqa: E402

P = argparse.ArgumentParser()
P.add_argument("--ref", default="/tmp/ambs_ref")
P.add_argument("--batch", type=int, default=8)
P.add_argument("--action_dim", type=int, default=6)
P.add_argument("--seed", type=int, default=0)
P.add_argument("--updates", type=int, default=3)
ARGS = P.parse_args()

# ---------------------------------------------------------------------------------------------------------
# import the released code with stubs for kornia / gym
# ---------------------------------------------------------------------------------------------------------
sys.path.insert(0, ARGS.ref)
_k = types.ModuleType("kornia")
_k.augmentation = types.SimpleNamespace(RandomCrop=lambda *a, **k: __import__("torch").nn.Identity())
sys.modules.setdefault("kornia", _k)
_g = types.ModuleType("gym")
_g.Wrapper = object
sys.modules.setdefault("gym", _g)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

torch.manual_seed(0)
torch.set_num_threads(2)
import agent.ambs_agent as ref_agent_mod  # noqa: E402

B, A = ARGS.batch, ARGS.action_dim
H = W = 84
C = 9
ROWS = []  # (quantity, ours, theirs, max abs, max rel)


def t2n(x):
    return x.detach().cpu().double().numpy()


def cmp(name, ours, theirs, note=""):
    o = np.asarray(ours, np.float64)
    t = np.asarray(theirs, np.float64)
    assert o.shape == t.shape, (name, o.shape, t.shape)
    d = np.abs(o - t)
    scale = np.maximum(np.abs(t).max(), 1e-12)
    mabs = float(d.max()) if d.size else 0.0
    mrel = mabs / scale  # max abs diff relative to the largest |value|
    show = lambda x: (f"{x.item():.6g}" if x.size == 1 else f"|.|max={np.abs(x).max():.4g}")  # noqa: E731
    ROWS.append((name, show(o), show(t), mabs, mrel, note))
    flag = "" if mrel < 1e-3 else "   <== DIFFERS"
    print(f"{name:48s} ours={show(o):>18s} ref={show(t):>18s} maxabs={mabs:.3e} rel={mrel:.3e}{flag} {note}")
    return mrel


# ---------------------------------------------------------------------------------------------------------
# our state, perturbed
# ---------------------------------------------------------------------------------------------------------
cfg = LearnerConfig()
state0 = learner.create(cfg, (H, W, C), A, jax.random.PRNGKey(ARGS.seed))
rng = np.random.default_rng(ARGS.seed + 1)


def perturb(tree, frac=0.3):
    def f(x):
        x = np.asarray(x)
        s = float(x.std()) if x.size > 1 and x.std() > 0 else 0.05
        return jnp.asarray(x + frac * s * rng.standard_normal(x.shape), jnp.float32)
    return jax.tree_util.tree_map(f, tree)


def perturb_ln(tree):
    """LayerNorm scales 1 + 0.1 N, biases 0.05 N (the generic perturbation leaves scale == 1 + 0.3*0.05 N)."""
    def visit(d):
        if isinstance(d, dict):
            out = {}
            for k, v in d.items():
                if k.startswith("LayerNorm"):
                    out[k] = {"scale": jnp.asarray(1.0 + 0.1 * rng.standard_normal(v["scale"].shape), jnp.float32),
                              "bias": jnp.asarray(0.05 * rng.standard_normal(v["bias"].shape), jnp.float32)}
                else:
                    out[k] = visit(v)
            return out
        return d
    return visit(tree)


enc = perturb_ln(perturb({"trunk": state0.encoder["trunk"], "head": state0.encoder["head"]}))
enc["eta"] = jnp.asarray([0.3, -0.2], jnp.float32)
tenc = perturb_ln(perturb({"trunk": enc["trunk"], "head": enc["head"]}, 0.1))
tenc["eta"] = jnp.asarray([0.25, -0.1], jnp.float32)
critic = perturb(state0.critic)
tcritic = perturb(critic, 0.1)
actor = perturb_ln(perturb(state0.actor))
model = perturb_ln(perturb(state0.model))
log_alpha = jnp.asarray(math.log(0.07), jnp.float32)
state = state0.replace(
    encoder=enc, critic=critic, actor=actor, model=model, log_alpha=log_alpha, target_encoder=tenc,
    target_critic=tcritic,
    critic_opt=learner.critic_optimizer(cfg).init({"encoder": enc, "q": critic["q"]}),
    encoder_opt=learner.encoder_optimizer(cfg).init({"trunk": enc["trunk"], "head": enc["head"]}),
    model_opt=learner.model_optimizer(cfg).init(model), actor_opt=learner.actor_optimizer(cfg).init(actor),
    alpha_opt=learner.alpha_optimizer(cfg).init(log_alpha))
nets = state.nets

# batch: smooth-ish random images (a low-res random field upsampled + noise) so the crop matters
def smooth_images():
    coarse = rng.integers(0, 256, (B, 12, 12, C)).astype(np.float64)
    return np.clip(np.kron(coarse, np.ones((1, 7, 7, 1))) + rng.normal(0, 20, (B, H, W, C)), 0, 255).astype(np.uint8)


obs_np = smooth_images()
nxt_np = smooth_images()
act_np = rng.uniform(-1, 1, (B, A)).astype(np.float32)
rew_np = rng.uniform(0, 4, (B,)).astype(np.float32)  # cheetah: [0, 1] per step x action repeat 4
batch = learner.Batch(obs=jnp.asarray(obs_np), action=jnp.asarray(act_np), reward=jnp.asarray(rew_np),
                      next_obs=jnp.asarray(nxt_np))

# ---------------------------------------------------------------------------------------------------------
# the released agent, with our weights
# ---------------------------------------------------------------------------------------------------------
ag = ref_agent_mod.AMBSRatioAgent(
    obs_shape=(C, H, W), action_shape=(A,), device=torch.device("cpu"), transition_model_type="probabilistic",
    hidden_dim=1024, discount=0.99, init_temperature=0.1, alpha_lr=1e-4, alpha_beta=0.5, actor_lr=5e-4,
    actor_beta=0.9, actor_log_std_min=-10, actor_log_std_max=2, actor_update_freq=2, encoder_stride=1,
    critic_lr=5e-4, critic_beta=0.9, critic_tau=0.01, critic_target_update_freq=2, encoder_type="pixel",
    encoder_feature_dim=100, encoder_lr=5e-4, encoder_tau=0.05, decoder_type="identity", decoder_lr=5e-4,
    decoder_update_freq=1, decoder_weight_lambda=0.0, num_layers=4, num_filters=32, bisim_coef=0.5,
    sep_rew_dyn=True, sep_rew_ratio=0.5, adaptive_ratio=True, deep_metric=True)

CONV_OUT = 35


def tt(x):
    return torch.tensor(np.asarray(x, np.float32))


def fc_in_perm(kernel):
    """our Dense kernel (35*35*32 [h,w,c], out) -> torch weight (out, 32*35*35 [c,h,w])."""
    k = np.asarray(kernel).reshape(CONV_OUT, CONV_OUT, 32, -1).transpose(2, 0, 1, 3).reshape(32 * CONV_OUT ** 2, -1)
    return k.T


def fc_in_perm_back(weight):
    """torch (out, [c,h,w]) -> ours ([h,w,c], out)."""
    w = np.asarray(weight).T.reshape(32, CONV_OUT, CONV_OUT, -1).transpose(1, 2, 0, 3)
    return w.reshape(CONV_OUT ** 2 * 32, -1)


def set_(p, v):
    with torch.no_grad():
        assert tuple(p.shape) == tuple(v.shape), (p.shape, v.shape)
        p.copy_(tt(v))


def load_encoder(tenc_mod, e, actor_head=None):
    tr = e["trunk"]["params"]
    for i in range(4):
        set_(tenc_mod.convs[i].weight, np.asarray(tr[f"Conv_{i}"]["kernel"]).transpose(3, 2, 0, 1))
        set_(tenc_mod.convs[i].bias, tr[f"Conv_{i}"]["bias"])
    hd = e["head"]["params"] if actor_head is None else actor_head
    set_(tenc_mod.fc.weight, fc_in_perm(hd["Dense_0"]["kernel"]))
    set_(tenc_mod.fc.bias, hd["Dense_0"]["bias"])
    set_(tenc_mod.ln.weight, hd["LayerNorm_0"]["scale"])
    set_(tenc_mod.ln.bias, hd["LayerNorm_0"]["bias"])


def load_mlp(seq, p, idx=(0, 2, 4), vm=None):
    for j, i in enumerate(idx):
        k, b = p[f"Dense_{j}"]["kernel"], p[f"Dense_{j}"]["bias"]
        if vm is not None:
            k, b = k[vm], b[vm]
        set_(seq[i].weight, np.asarray(k).T)
        set_(seq[i].bias, b)


def load_torchdense(lin, p):
    set_(lin.weight, np.asarray(p["kernel"]).T)
    set_(lin.bias, p["bias"])


def port(st):
    load_encoder(ag.critic.encoder, st.encoder)
    set_(ag.critic.encoder.ratio, st.encoder["eta"])
    load_encoder(ag.critic_target.encoder, st.target_encoder)
    set_(ag.critic_target.encoder.ratio, st.target_encoder["eta"])
    q, tq = st.critic["q"]["params"]["VmapMLP_0"], st.target_critic["q"]["params"]["VmapMLP_0"]
    load_mlp(ag.critic.Q1.trunk, q, vm=0)
    load_mlp(ag.critic.Q2.trunk, q, vm=1)
    load_mlp(ag.critic_target.Q1.trunk, tq, vm=0)
    load_mlp(ag.critic_target.Q2.trunk, tq, vm=1)
    ap = st.actor["params"]
    assert ag.actor.encoder.convs[0].weight is ag.critic.encoder.convs[0].weight  # tied
    load_encoder(ag.actor.encoder, st.encoder, actor_head=ap["head"])
    assert float(ag.actor.encoder.ratio.abs().sum()) == 0.0
    load_mlp(ag.actor.trunk, ap["mlp"])
    m = st.model
    load_torchdense(ag.deep_metric_rew[0], m["f_r"]["params"]["TorchDense_0"])
    load_torchdense(ag.deep_metric_rew[2], m["f_r"]["params"]["TorchDense_1"])
    load_torchdense(ag.deep_metric_dyn[0], m["f_d"]["params"]["TorchDense_0"])
    load_torchdense(ag.deep_metric_dyn[2], m["f_d"]["params"]["TorchDense_1"])
    d = m["dyn"]["params"]
    load_torchdense(ag.transition_model.fc, d["TorchDense_0"])
    set_(ag.transition_model.ln.weight, d["LayerNorm_0"]["scale"])
    set_(ag.transition_model.ln.bias, d["LayerNorm_0"]["bias"])
    load_torchdense(ag.transition_model.fc_mu, d["mu"])
    load_torchdense(ag.transition_model.fc_sigma, d["sigma"])
    r = m["decoder"]["params"]
    load_torchdense(ag.reward_decoder[0], r["TorchDense_0"])
    set_(ag.reward_decoder[1].weight, r["LayerNorm_0"]["scale"])
    set_(ag.reward_decoder[1].bias, r["LayerNorm_0"]["bias"])
    load_torchdense(ag.reward_decoder[3], r["TorchDense_1"])
    with torch.no_grad():
        ag.log_alpha.copy_(torch.tensor(float(st.log_alpha), dtype=ag.log_alpha.dtype))


def read_back(agent):
    """The released agent's parameters in our pytree layout (numpy)."""
    def enc_of(e, head_only=False):
        out = {"head": {"params": {"Dense_0": {"kernel": fc_in_perm_back(t2n(e.fc.weight)), "bias": t2n(e.fc.bias)},
                                   "LayerNorm_0": {"scale": t2n(e.ln.weight), "bias": t2n(e.ln.bias)}}}}
        if not head_only:
            out["trunk"] = {"params": {f"Conv_{i}": {"kernel": t2n(e.convs[i].weight).transpose(2, 3, 1, 0),
                                                     "bias": t2n(e.convs[i].bias)} for i in range(4)}}
            out["eta"] = t2n(e.ratio)
        return out

    def mlp_of(seq):
        return {f"Dense_{j}": {"kernel": t2n(seq[i].weight).T, "bias": t2n(seq[i].bias)}
                for j, i in enumerate((0, 2, 4))}

    def q_of(c):
        a, b = mlp_of(c.Q1.trunk), mlp_of(c.Q2.trunk)
        return {"q": {"params": {"VmapMLP_0": jax.tree_util.tree_map(lambda x, y: np.stack([x, y]), a, b)}}}

    def td(lin):
        return {"kernel": t2n(lin.weight).T, "bias": t2n(lin.bias)}

    tm, rd = agent.transition_model, agent.reward_decoder
    return {
        "encoder": enc_of(agent.critic.encoder),
        "critic": q_of(agent.critic),
        "actor": {"params": {"head": enc_of(agent.actor.encoder, True)["head"]["params"],
                             "mlp": mlp_of(agent.actor.trunk)}},
        "model": {"f_r": {"params": {"TorchDense_0": td(agent.deep_metric_rew[0]),
                                     "TorchDense_1": td(agent.deep_metric_rew[2])}},
                  "f_d": {"params": {"TorchDense_0": td(agent.deep_metric_dyn[0]),
                                     "TorchDense_1": td(agent.deep_metric_dyn[2])}},
                  "dyn": {"params": {"TorchDense_0": td(tm.fc), "mu": td(tm.fc_mu), "sigma": td(tm.fc_sigma),
                                     "LayerNorm_0": {"scale": t2n(tm.ln.weight), "bias": t2n(tm.ln.bias)}}},
                  "decoder": {"params": {"TorchDense_0": td(rd[0]), "TorchDense_1": td(rd[3]),
                                         "LayerNorm_0": {"scale": t2n(rd[1].weight), "bias": t2n(rd[1].bias)}}}},
        "log_alpha": t2n(agent.log_alpha),
        "target_encoder": enc_of(agent.critic_target.encoder),
        "target_critic": q_of(agent.critic_target),
    }


port(state)
# sanity: the port round-trips
rb = read_back(ag)
for k in ("encoder", "critic", "actor", "model", "target_encoder", "target_critic"):
    err = max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda a, b: float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max()), getattr(state, k),
        rb[k])))
    assert err == 0.0, (k, err)


def nchw(x):
    return torch.tensor(np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2).astype(np.float32)))


# ---------------------------------------------------------------------------------------------------------
# our random draws for one update (exactly as learner._update derives them)
# ---------------------------------------------------------------------------------------------------------
def our_draws(st):
    rng_, k_aug, k_target, k_perm, k_model, k_actor = jax.random.split(st.rng, 6)
    obs_views, next_views = learner.make_views(cfg, k_aug, batch)
    return dict(
        k_aug=k_aug, k_target=k_target, k_perm=k_perm, k_model=k_model, k_actor=k_actor,
        obs_views=obs_views, next_views=next_views,
        perm=np.asarray(jax.random.permutation(k_perm, B)),
        target_noise=np.asarray(jax.random.normal(k_target, (2 * B, A), jnp.float32)),
        model_noise=np.asarray(jax.random.normal(k_model, (B, cfg.latent_dim), jnp.float32)),
        actor_noise=np.asarray(jax.random.normal(k_actor, (B, A), jnp.float32)),
    )


# ---------------------------------------------------------------------------------------------------------
# instrumentation of the released code
# ---------------------------------------------------------------------------------------------------------
class FakeL:
    def __init__(self):
        self.d = {}

    def log(self, k, v, step):
        self.d[k] = float(v.detach()) if torch.is_tensor(v) else float(v)

    def __getattr__(self, name):  # log_histogram, log_param, log_image ...
        return lambda *a, **k: None


class FakeReplay:
    def sample(self):
        return (nchw(obs_np), torch.tensor(act_np), None, torch.tensor(rew_np)[:, None], nchw(nxt_np),
                torch.ones(B, 1))


def names_of(*mods_prefix):
    out = {}
    for prefix, mod in mods_prefix:
        for n, p in mod.named_parameters():
            out.setdefault(id(p), prefix + n)
    out[id(ag.log_alpha)] = "log_alpha"
    return out


NAMES = names_of(("critic.", ag.critic), ("actor.", ag.actor), ("transition_model.", ag.transition_model),
                 ("reward_decoder.", ag.reward_decoder), ("f_r.", ag.deep_metric_rew), ("f_d.", ag.deep_metric_dyn))


def run_released(draws, step):
    """One agent.update of the released code with our random draws injected; returns captured quantities."""
    cap = {"mse": [], "clip": {}, "grads": {}}
    views = [nchw(draws["obs_views"][1]), nchw(draws["next_views"][1]),  # aug_obs = v2, aug_next_obs = n2
             nchw(draws["obs_views"][0]), nchw(draws["next_views"][0])]  # obs = v1, next_obs = n1
    calls = iter(views)
    ag.aug_trans = lambda x: next(calls)
    noises = iter([torch.tensor(draws["target_noise"]), torch.tensor(draws["model_noise"]),
                   torch.tensor(draws["actor_noise"])])
    orig_randn_like, orig_perm, orig_mse = torch.randn_like, np.random.permutation, F.mse_loss
    orig_clip = torch.nn.utils.clip_grad.clip_grad_norm_

    def fake_randn_like(x, *a, **k):
        n = next(noises)
        assert tuple(n.shape) == tuple(x.shape), (n.shape, x.shape)
        return n.to(x.dtype)

    def fake_perm(n):
        assert n == B
        return draws["perm"].copy()

    def rec_mse(inp, tgt, *a, **k):
        cap["mse"].append((inp.detach().clone(), tgt.detach().clone()))
        return orig_mse(inp, tgt, *a, **k)

    def rec_clip(params, max_norm, *a, **k):
        params = list(params)
        which = "critic" if any(p is ag.critic.Q1.trunk[0].weight for p in params) else "actor"
        cap["clip"][which] = {NAMES[id(p)]: p.grad.detach().clone() for p in params if p.grad is not None}
        norm = orig_clip(params, max_norm, *a, **k)
        cap["clip"][which + "_norm"] = float(norm)
        return norm

    opt_steps = {}
    for oname in ("critic_optimizer", "encoder_optimizer", "decoder_optimizer", "actor_optimizer",
                  "log_alpha_optimizer"):
        opt = getattr(ag, oname)
        orig_step = opt.step

        def wrapped(*a, _o=opt, _s=orig_step, _n=oname, **k):
            cap["grads"][_n] = {NAMES.get(id(p), "?"): p.grad.detach().clone()
                                for g in _o.param_groups for p in g["params"] if p.grad is not None}
            return _s(*a, **k)
        opt.step = wrapped
        opt_steps[oname] = (opt, orig_step)

    # capture the two pieces of the representation loss
    orig_enc, orig_trm = ag.update_encoder, ag.update_transition_reward_model

    def enc_wrap(*a, **k):
        v = orig_enc(*a, **k)
        cap["encoder_loss"] = float(v.detach())
        return v

    def trm_wrap(*a, **k):
        v = orig_trm(*a, **k)
        cap["transition_reward_loss"] = float(v.detach())
        return v

    ag.update_encoder, ag.update_transition_reward_model = enc_wrap, trm_wrap
    # the critic target: Q-bar and log pi at the next views
    L = FakeL()
    torch.randn_like = fake_randn_like
    np.random.permutation = fake_perm
    F.mse_loss = rec_mse
    torch.nn.utils.clip_grad.clip_grad_norm_ = rec_clip
    try:
        ag.update(FakeReplay(), L, step)
    finally:
        torch.randn_like, np.random.permutation, F.mse_loss = orig_randn_like, orig_perm, orig_mse
        torch.nn.utils.clip_grad.clip_grad_norm_ = orig_clip
        for oname, (opt, s) in opt_steps.items():
            opt.step = s
        ag.update_encoder, ag.update_transition_reward_model = orig_enc, orig_trm
        del ag.aug_trans
    assert next(noises, None) is None or step % 2 != 0, "not every injected noise was consumed"
    cap["log"] = L.d
    return cap


# ---------------------------------------------------------------------------------------------------------
# our side, piecewise (mirrors learner._update, to expose the intermediate values and pre-clip gradients)
# ---------------------------------------------------------------------------------------------------------
def gnorm(t):
    return float(optax.global_norm(t))


def ours_piecewise(st, dr):
    out = {}
    obs_views, next_views = dr["obs_views"], dr["next_views"]
    v1, n1 = obs_views[0], next_views[0]
    # encoder forward
    conv, h = losses.encode(nets, st.encoder, v1)
    out["conv_v1"], out["h_v1"] = conv, h
    target = losses.critic_target(nets, cfg, losses.TargetInputs(st.encoder, st.target_encoder, st.target_critic["q"],
                                                                 st.actor, st.log_alpha, next_views, batch.reward),
                                  dr["k_target"])
    out["target"] = target
    cp = {"encoder": st.encoder, "q": st.critic["q"]}
    (closs, c_aux), g = jax.value_and_grad(losses.critic_loss, has_aux=True)(cp, nets, cfg, obs_views,
                                                                               batch.action, target)
    out["critic_loss"], out["critic_grads"], out["critic_gnorm"] = closs, g, gnorm(g)
    q = nets.critic.apply(st.critic["q"], losses.critic_input(h, st.encoder["eta"], cfg)[0], batch.action)
    out["q_v1"] = q
    upd, _ = learner.critic_optimizer(cfg).update(g, st.critic_opt, cp)
    cp = optax.apply_updates(cp, upd)
    encoder = cp["encoder"]
    # representation
    perm = jnp.asarray(dr["perm"])
    rp = {"encoder": {"trunk": encoder["trunk"], "head": encoder["head"]}, "model": st.model}
    (rl, r_aux), rg = jax.value_and_grad(losses.representation_loss, has_aux=True)(
        rp, nets, cfg, losses.RepresentationInputs(encoder["eta"], st.actor, obs_views, n1, batch.action, batch.reward,
                                                   perm), dr["k_model"])
    out["rep_total"], out["r_aux"], out["rep_grads"] = rl, r_aux, rg
    # the reward / dynamics halves of l(Theta), recomputed from our modules (the loss returns only their sum)
    conv_b, hh = losses.encode(nets, rp["encoder"], losses._flat(obs_views))
    h1, h2 = hh[:B], hh[B:]
    c = losses.part_weights(encoder["eta"], cfg)[1]
    mean, _ = nets.actor.apply(st.actor, conv_b[:B])
    mu, sig = nets.dyn.apply(st.model["dyn"], h1[:, 50:], jnp.tanh(mean))
    from ambs_jax import bisim
    rt = bisim.reward_target(batch.reward, batch.reward[perm], "official")
    dt = bisim.dynamics_target(mu, sig, mu[perm], sig[perm], "official", cfg.discount)
    f = lambda n, x, y: jnp.square(getattr(nets, n).apply(st.model[n], x, y))  # noqa: E731
    fr = jnp.concatenate([f("f_r", h1[:, :50], h1[perm, :50]), f("f_r", h1[perm, :50], h2[:, :50])])
    fd = jnp.concatenate([f("f_d", h1[:, 50:], h1[perm, 50:]), f("f_d", h1[perm, 50:], h2[:, 50:])])
    rt2, dt2 = jnp.concatenate([rt, rt]), jnp.concatenate([dt, dt])
    out["rep_reward_part"] = 0.5 * jnp.mean(jnp.square((1 - c) * fr - (1 - c) * rt2))
    out["rep_dyn_part"] = 0.5 * jnp.mean(jnp.square(c * fd - c * dt2))
    out["dyn_dist_mean"] = jnp.mean(dt) / cfg.discount
    out["dyn_mu_abs"], out["dyn_sigma_abs"] = jnp.mean(jnp.abs(mu)), jnp.mean(jnp.abs(sig))
    eu, _ = learner.encoder_optimizer(cfg).update(rg["encoder"], st.encoder_opt, rp["encoder"])
    ne = optax.apply_updates(rp["encoder"], eu)
    encoder = {"trunk": ne["trunk"], "head": ne["head"], "eta": encoder["eta"]}
    # actor
    conv, hz = losses.encode(nets, encoder, v1)
    z, _ = losses.critic_input(hz, encoder["eta"], cfg)
    (al, a_aux), ag_ = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        st.actor, nets, cfg, conv, z, cp["q"], st.log_alpha, dr["k_actor"])
    out["actor_loss"], out["actor_grads"], out["actor_gnorm"], out["log_prob"] = al, ag_, gnorm(ag_), \
        a_aux["log_prob"]
    (tl, _), tg = jax.value_and_grad(losses.alpha_loss, has_aux=True)(st.log_alpha, a_aux["log_prob"],
                                                                       state.target_entropy)
    out["alpha_loss"], out["alpha_grad"] = tl, tg
    mean_a, log_std_a = nets.actor.apply(st.actor, conv)
    out["actor_log_std"] = log_std_a
    return out


def pregrad(tree_grads, path):
    x = tree_grads
    for p in path:
        x = x[p]
    return np.asarray(x)


# ---------------------------------------------------------------------------------------------------------
# run
# ---------------------------------------------------------------------------------------------------------
print(f"torch {torch.__version__}, jax {jax.__version__}, B={B}, A={A}, float32 on CPU")
dr = our_draws(state)
ours = ours_piecewise(state, dr)

# 1. encoder forward (before any update) on view v1
with torch.no_grad():
    x = nchw(dr["obs_views"][0])
    conv_t = ag.critic.encoder.forward_conv(x)
    out_t, pre_t = ag.critic.encoder(x, pre_ratio=True)
conv_o = np.asarray(ours["conv_v1"]).reshape(B, 35, 35, 32).transpose(0, 3, 1, 2).reshape(B, -1)
print("\n--- 1. encoder forward (v1) ---")
cmp("conv trunk output (B, 39200)", conv_o, t2n(conv_t))
cmp("embedding h = LN(Dense) (B, 100)", ours["h_v1"], t2n(pre_t))
z_o = losses.critic_input(ours["h_v1"], state.encoder["eta"], cfg)[0]
cmp("critic input [(1-c) phi_r, c phi_d]", z_o, t2n(out_t))
with torch.no_grad():
    q1t, q2t = ag.critic(x, torch.tensor(act_np))
cmp("Q1(v1, a)", ours["q_v1"][0], t2n(q1t)[:, 0])
cmp("Q2(v1, a)", ours["q_v1"][1], t2n(q2t)[:, 0])
with torch.no_grad():
    mu_t, _, _, ls_t = ag.actor(x, compute_pi=False, compute_log_pi=False)
m_o, ls_o = nets.actor.apply(state.actor, ours["conv_v1"])
cmp("actor tanh(mean)(v1)", jnp.tanh(m_o), t2n(mu_t))
cmp("actor log_std(v1)", ls_o, t2n(ls_t))

# the full released update, step 0 (actor + targets too)
cap = run_released(dr, step=0)
Ld = cap["log"]

print("\n--- 2. critic ---")
tgt_t = t2n(cap["mse"][0][1])[:B, 0]
cmp("critic target y (B,)", ours["target"], tgt_t)
cmp("critic loss", ours["critic_loss"], Ld["train_critic/loss"])
cmp("critic grad global norm (pre-clip)", ours["critic_gnorm"], cap["clip"]["critic_norm"])
cg, tg = ours["critic_grads"], cap["clip"]["critic"]
cmp("d/d conv0 kernel", pregrad(cg, ["encoder", "trunk", "params", "Conv_0", "kernel"]),
    t2n(tg["critic.encoder.convs.0.weight"]).transpose(2, 3, 1, 0))
cmp("d/d conv3 bias", pregrad(cg, ["encoder", "trunk", "params", "Conv_3", "bias"]),
    t2n(tg["critic.encoder.convs.3.bias"]))
cmp("d/d encoder Dense kernel", pregrad(cg, ["encoder", "head", "params", "Dense_0", "kernel"]),
    fc_in_perm_back(t2n(tg["critic.encoder.fc.weight"])))
cmp("d/d encoder LN scale", pregrad(cg, ["encoder", "head", "params", "LayerNorm_0", "scale"]),
    t2n(tg["critic.encoder.ln.weight"]))
cmp("d/d eta", pregrad(cg, ["encoder", "eta"]), t2n(tg["critic.encoder.ratio"]))
cmp("d/d Q1 first layer kernel", pregrad(cg, ["q", "params", "VmapMLP_0", "Dense_0", "kernel"])[0],
    t2n(tg["critic.Q1.trunk.0.weight"]).T)
cmp("d/d Q2 last layer kernel", pregrad(cg, ["q", "params", "VmapMLP_0", "Dense_2", "kernel"])[1],
    t2n(tg["critic.Q2.trunk.4.weight"]).T)

print("\n--- 3. representation (official form) ---")
ra = ours["r_aux"]
cmp("l(Theta) (encoder_loss, before x0.5)", ra["representation_loss"], cap["encoder_loss"])
cmp("  reward part 0.5 mean((1-c)f_r^2-(1-c)huber)^2", ours["rep_reward_part"], Ld["train_ae/encoder_loss_rew"])
cmp("  dynamics part 0.5 mean(c f_d^2 - c g W)^2", ours["rep_dyn_part"],
    cap["encoder_loss"] - Ld["train_ae/encoder_loss_rew"])
cmp("  mean dyn distance sqrt(dmu^2+dsig^2)", ours["dyn_dist_mean"], Ld["train_ae/encoder_dyn_dist"])
cmp("  mean |mu| of P-hat (policy action)", ours["dyn_mu_abs"], Ld["train_ae/encoder_dyn_mu"])
cmp("  mean sigma of P-hat (policy action)", ours["dyn_sigma_abs"], Ld["train_ae/encoder_dyn_sigma"])
cmp("  mean |phi_r| (updated encoder)", ra["phi_r_norm"], Ld["train_ae/encoder_h_rew"])
cmp("  mean |phi_d| (updated encoder)", ra["phi_d_norm"], Ld["train_ae/encoder_h_dyn"])
cmp("transition loss", ra["transition_loss"], Ld["train_ae/transition_loss"])
rdec_t = float(F.mse_loss(cap["mse"][2][0], cap["mse"][2][1]))
cmp("reward-decoder MSE", ra["reward_decoder_loss"], rdec_t)
cmp("model loss (transition + decoder)", ra["model_loss"], cap["transition_reward_loss"])
cmp("total 0.5 l + 0.01 model", ours["rep_total"], 0.5 * cap["encoder_loss"] + 0.01 * cap["transition_reward_loss"])
rg, eg, dg = ours["rep_grads"], cap["grads"]["encoder_optimizer"], cap["grads"]["decoder_optimizer"]
cmp("d/d conv0 kernel (rep)", pregrad(rg, ["encoder", "trunk", "params", "Conv_0", "kernel"]),
    t2n(eg["critic.encoder.convs.0.weight"]).transpose(2, 3, 1, 0))
cmp("d/d encoder Dense kernel (rep)", pregrad(rg, ["encoder", "head", "params", "Dense_0", "kernel"]),
    fc_in_perm_back(t2n(eg["critic.encoder.fc.weight"])))
cmp("d/d encoder LN bias (rep)", pregrad(rg, ["encoder", "head", "params", "LayerNorm_0", "bias"]),
    t2n(eg["critic.encoder.ln.bias"]))
print("  eta gets a rep gradient in released code:", "critic.encoder.ratio" in eg and
      float(eg["critic.encoder.ratio"].abs().sum()) != 0.0)
cmp("d/d f_r layer 0", pregrad(rg, ["model", "f_r", "params", "TorchDense_0", "kernel"]), t2n(dg["f_r.0.weight"]).T)
cmp("d/d f_d layer 0", pregrad(rg, ["model", "f_d", "params", "TorchDense_0", "kernel"]), t2n(dg["f_d.0.weight"]).T)
cmp("d/d P-hat fc", pregrad(rg, ["model", "dyn", "params", "TorchDense_0", "kernel"]),
    t2n(dg["transition_model.fc.weight"]).T)
cmp("d/d P-hat sigma head", pregrad(rg, ["model", "dyn", "params", "sigma", "kernel"]),
    t2n(dg["transition_model.fc_sigma.weight"]).T)
cmp("d/d reward decoder layer 0", pregrad(rg, ["model", "decoder", "params", "TorchDense_0", "kernel"]),
    t2n(dg["reward_decoder.0.weight"]).T)

print("\n--- 4. actor and temperature ---")
cmp("actor loss", ours["actor_loss"], Ld["train_actor/loss"])
cmp("actor grad global norm (pre-clip)", ours["actor_gnorm"], cap["clip"]["actor_norm"])
agr, atg = ours["actor_grads"], cap["clip"]["actor"]
cmp("d/d actor MLP layer 0", pregrad(agr, ["params", "mlp", "Dense_0", "kernel"]), t2n(atg["actor.trunk.0.weight"]).T)
cmp("d/d actor MLP last layer", pregrad(agr, ["params", "mlp", "Dense_2", "kernel"]),
    t2n(atg["actor.trunk.4.weight"]).T)
cmp("d/d actor head Dense", pregrad(agr, ["params", "head", "Dense_0", "kernel"]),
    fc_in_perm_back(t2n(atg["actor.encoder.fc.weight"])))
print("  actor loss sends gradient to the conv trunk in released code:",
      any(k.startswith("actor.encoder.convs") and float(v.abs().sum()) != 0 for k, v in atg.items()))
ent_o = 0.5 * A * (1.0 + np.log(2 * np.pi)) + np.asarray(ours["actor_log_std"]).sum(-1)
cmp("Gaussian entropy (released's logged 'entropy')", ent_o.mean(), Ld["train_actor/entropy"])
cmp("alpha loss", ours["alpha_loss"], Ld["train_alpha/loss"])
cmp("d/d log_alpha", ours["alpha_grad"], t2n(cap["grads"]["log_alpha_optimizer"]["log_alpha"]))

# 5. full updates: parameters after 1..N updates
print("\n--- 5. full updates: parameters after each update (ours: learner._update, jitted, no donation) ---")
upd = jax.jit(learner._update)
st = state
for t in range(ARGS.updates):
    if t > 0:
        dr = our_draws(st)
        run_released(dr, step=t)
    st, met = upd(st, batch)
    ref = read_back(ag)
    print(f"after update {t + 1} (schedule step {t}: actor+targets {'yes' if t % 2 == 0 else 'no'})")
    for k in ("encoder", "critic", "actor", "model", "log_alpha", "target_encoder", "target_critic"):
        o_leaves = jax.tree_util.tree_leaves_with_path(getattr(st, k))
        r_leaves = dict(jax.tree_util.tree_leaves_with_path(ref[k]))
        s_leaves = dict(jax.tree_util.tree_leaves_with_path(getattr(state, k)))
        worst = (0.0, "", 0.0)
        nbad = ntot = 0
        for path, o in o_leaves:
            r = r_leaves[path]
            s = s_leaves[path]
            d = float(np.abs(np.asarray(o, np.float64) - np.asarray(r, np.float64)).max())
            moved = float(np.abs(np.asarray(r, np.float64) - np.asarray(s, np.float64)).max())
            rel = d / max(moved, 1e-12)
            el = np.abs(np.asarray(o, np.float64) - np.asarray(r, np.float64))
            nbad += int((el > 0.01 * max(moved, 1e-12)).sum())
            ntot += el.size
            if rel > worst[0] or worst[1] == "":
                worst = (rel, jax.tree_util.keystr(path), d, moved)
        # Adam's first steps are ~lr*g/(|g|+1e-8): elements with |g| <~ 1e-7 amplify float32 noise to O(lr), so
        # the worst element is not informative; flag a group only if > 0.01% of its elements differ by > 1% of
        # the leaf's largest move (section 7 shows the optimisers agree exactly on identical gradients).
        frac = nbad / max(ntot, 1)
        flag = "" if frac < 1e-4 else "   <== DIFFERS"
        print(f"   {k:15s} worst leaf {worst[1]:50s} |ours-ref|={worst[2]:.3e} |ref move|={worst[3]:.3e} "
              f"ratio={worst[0]:.2e}; elements off by >1% of move: {nbad}/{ntot} ({frac * 100:.4f}%){flag}")
        ROWS.append((f"params after update {t + 1}: {k}", worst[1], "", worst[2], frac * 10,
                     "last cols: worst abs diff, 10 x fraction of elements off by >1% of move (flag > 1e-3)"))

print("\nSummary: quantities with relative difference > 1e-3:")
bad = [r for r in ROWS if r[4] > 1e-3]
for r in bad:
    print("  ", r)
if not bad:
    print("   none")

# ---------------------------------------------------------------------------------------------------------
# 6. every gradient leaf of step 0 (norms), to locate any difference in the global norms
# ---------------------------------------------------------------------------------------------------------
def _ref_leaf(named):
    def m(ks, named=named):
        import re
        g = lambda n: t2n(named[n]) if n in named else None  # noqa: E731
        mm = re.match(r"\['encoder'\]\['trunk'\]\['params'\]\['Conv_(\d)'\]\['(kernel|bias)'\]", ks)
        if mm:
            x = g(f"critic.encoder.convs.{mm[1]}.{'weight' if mm[2] == 'kernel' else 'bias'}")
            return None if x is None else (x.transpose(2, 3, 1, 0) if mm[2] == "kernel" else x)
        if "['encoder']['head']" in ks:
            if "Dense_0" in ks:
                return fc_in_perm_back(g("critic.encoder.fc.weight")) if "kernel" in ks else g("critic.encoder.fc.bias")
            return g("critic.encoder.ln.weight") if "scale" in ks else g("critic.encoder.ln.bias")
        if ks == "['encoder']['eta']":
            return g("critic.encoder.ratio")
        mm = re.match(r"\['q'\]\['params'\]\['VmapMLP_0'\]\['Dense_(\d)'\]\['(kernel|bias)'\]", ks)
        if mm:
            i = 2 * int(mm[1])
            w = "weight" if mm[2] == "kernel" else "bias"
            a, b = g(f"critic.Q1.trunk.{i}.{w}"), g(f"critic.Q2.trunk.{i}.{w}")
            return np.stack([a.T, b.T]) if w == "weight" else np.stack([a, b])
        mm = re.match(r"\['params'\]\['mlp'\]\['Dense_(\d)'\]\['(kernel|bias)'\]", ks)
        if mm:
            x = g(f"actor.trunk.{2 * int(mm[1])}.{'weight' if mm[2] == 'kernel' else 'bias'}")
            return x.T if mm[2] == "kernel" else x
        if "['params']['head']" in ks:
            if "Dense_0" in ks:
                return fc_in_perm_back(g("actor.encoder.fc.weight")) if "kernel" in ks else g("actor.encoder.fc.bias")
            return g("actor.encoder.ln.weight") if "scale" in ks else g("actor.encoder.ln.bias")
        return None
    return m


def _leafcmp(title, tree, named):
    print(title)
    m = _ref_leaf(named)
    for path, o in jax.tree_util.tree_leaves_with_path(tree):
        ks = jax.tree_util.keystr(path)
        r = m(ks)
        o = np.asarray(o, np.float64)
        if r is None:
            print(f"    {ks:62s} |ours|={np.linalg.norm(o):.6g}  NOT IN REF")
            continue
        print(f"    {ks:62s} |ours|={np.linalg.norm(o):.6g} |ref|={np.linalg.norm(r):.6g} "
              f"maxabs={np.abs(o - r).max():.3e}")
    print("    ref params with a gradient:", len(named))


print("\n--- 6. per-leaf gradients at update 1 (pre-clip) ---")
_leafcmp("critic", ours["critic_grads"], cap["clip"]["critic"])
_leafcmp("actor", ours["actor_grads"], cap["clip"]["actor"])
_gc = cap["clip"]["critic"]
print("released critic grad norm recomputed in float64 from its own grads:",
      math.sqrt(sum(float((v.double() ** 2).sum()) for v in _gc.values())), "; clip_grad_norm_ returned",
      cap["clip"]["critic_norm"])
print("released critic clip covers:", sorted(cap["clip"]["critic"]))
print("released actor clip covers:", sorted(cap["clip"]["actor"]))

# ---------------------------------------------------------------------------------------------------------
# 7. where do the post-update parameters differ? Adam's first step is ~ lr * g / (|g| + 1e-8): for elements
#    whose gradient is ~1e-8 or smaller, float32 noise in g moves the update by O(lr). Show, for update 1, the
#    share of elements that differ by > 1% of lr and the largest |g| among them; then feed the RELEASED
#    gradients to OUR optimisers (optax) and compare with the released parameters (optimiser semantics alone).
# ---------------------------------------------------------------------------------------------------------
print("\n--- 7. optimiser check: our optax chains applied to the released code's gradients (update 1) ---")
# redo update 1 on a fresh port, with fresh optimiser states
import collections  # noqa: E402
port(state)
for _o in (ag.critic_optimizer, ag.encoder_optimizer, ag.decoder_optimizer, ag.actor_optimizer,
           ag.log_alpha_optimizer):
    _o.state = collections.defaultdict(dict)
dr0 = our_draws(state)
cap0 = run_released(dr0, step=0)
ref1 = read_back(ag)


def to_tree(template, named):
    mm = _ref_leaf(named)
    return jax.tree_util.tree_map_with_path(lambda p, x: jnp.asarray(mm(jax.tree_util.keystr(p)), jnp.float32),
                                            template)


g_c = to_tree({"encoder": state.encoder, "q": state.critic["q"]}, cap0["clip"]["critic"])
cp = {"encoder": state.encoder, "q": state.critic["q"]}
u, _ = learner.critic_optimizer(cfg).update(g_c, state.critic_opt, cp)
cp = optax.apply_updates(cp, u)
enc_named = {k: v for k, v in cap0["grads"]["encoder_optimizer"].items()}
g_e = to_tree({"encoder": {"trunk": cp["encoder"]["trunk"], "head": cp["encoder"]["head"]}}, enc_named)["encoder"]
ep = {"trunk": cp["encoder"]["trunk"], "head": cp["encoder"]["head"]}
u, _ = learner.encoder_optimizer(cfg).update(g_e, state.encoder_opt, ep)
ep = optax.apply_updates(ep, u)
g_a = to_tree(state.actor, cap0["clip"]["actor"])
u, _ = learner.actor_optimizer(cfg).update(g_a, state.actor_opt, state.actor)
ap = optax.apply_updates(state.actor, u)


def worst(tree_o, tree_r, tree_s, label):
    w = (0, "", 0, 0)
    for (p, o), (_, r), (_, s) in zip(jax.tree_util.tree_leaves_with_path(tree_o),
                                      jax.tree_util.tree_leaves_with_path(tree_r),
                                      jax.tree_util.tree_leaves_with_path(tree_s)):
        d = float(np.abs(np.asarray(o, np.float64) - np.asarray(r, np.float64)).max())
        mv = float(np.abs(np.asarray(r, np.float64) - np.asarray(s, np.float64)).max())
        if d / max(mv, 1e-12) >= w[0]:
            w = (d / max(mv, 1e-12), jax.tree_util.keystr(p), d, mv)
    flag = "" if w[0] < 1e-2 else "   <== DIFFERS"
    print(f"   {label:28s} worst {w[1]:50s} |ours-ref|={w[2]:.3e} move={w[3]:.3e} ratio={w[0]:.2e}{flag}")
    ROWS.append((f"optimiser on released grads: {label}", w[1], "", w[2], w[0], "rel to move"))


worst({"eta": cp["encoder"]["eta"]}, {"eta": ref1["encoder"]["eta"]}, {"eta": state.encoder["eta"]}, "eta (critic Adam)")
worst(cp["q"], ref1["critic"]["q"], state.critic["q"], "Q heads (critic Adam+clip)")
worst(ep, {"trunk": ref1["encoder"]["trunk"], "head": ref1["encoder"]["head"]},
      {"trunk": state.encoder["trunk"], "head": state.encoder["head"]}, "encoder (critic+encoder Adam)")
worst(ap, ref1["actor"], state.actor, "actor (Adam+clip)")

print("\n--- 7b. full update 1: elements that differ by > 1% of the step, and their gradient size ---")
st1, _ = jax.jit(learner._update)(state, batch)
for lbl, o_t, r_t, s_t, g_t in (
        ("encoder Dense kernel", st1.encoder["head"]["params"]["Dense_0"]["kernel"],
         ref1["encoder"]["head"]["params"]["Dense_0"]["kernel"], state.encoder["head"]["params"]["Dense_0"]["kernel"],
         g_e["head"]["params"]["Dense_0"]["kernel"]),
        ("actor MLP Dense_0 kernel", st1.actor["params"]["mlp"]["Dense_0"]["kernel"],
         ref1["actor"]["params"]["mlp"]["Dense_0"]["kernel"], state.actor["params"]["mlp"]["Dense_0"]["kernel"],
         g_a["params"]["mlp"]["Dense_0"]["kernel"]),
        ("Q Dense_1 kernel", st1.critic["q"]["params"]["VmapMLP_0"]["Dense_1"]["kernel"],
         ref1["critic"]["q"]["params"]["VmapMLP_0"]["Dense_1"]["kernel"],
         state.critic["q"]["params"]["VmapMLP_0"]["Dense_1"]["kernel"],
         g_c["q"]["params"]["VmapMLP_0"]["Dense_1"]["kernel"])):
    d = np.abs(np.asarray(o_t, np.float64) - np.asarray(r_t, np.float64))
    mv = np.abs(np.asarray(r_t, np.float64) - np.asarray(s_t, np.float64)).max()
    bad = d > 0.01 * mv
    gabs = np.abs(np.asarray(g_t, np.float64))
    print(f"   {lbl:26s} {bad.mean() * 100:.4f}% of elements differ by >1% of the step; "
          f"max |g| among them {gabs[bad].max() if bad.any() else 0:.2e} (median |g| of the leaf {np.median(gabs):.2e})")
