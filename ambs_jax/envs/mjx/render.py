"""Pixels for the MJX backend: MJX's ray tracer (MuJoCo Warp) renders N worlds of `mjx_env.MJXEnv` in one call.

The physics stays MJX's JAX implementation (`mjx_env`); the renderer needs only the poses of what it draws, so a
world's JAX data is turned into the Warp data the ray tracer reads: geom and camera poses from MJX's kinematics and
``camlight``, light poses computed here (MJX's JAX implementation leaves them out), everything else from a template.

    env = MJXEnv("cheetah_run")
    renderer = MJXRenderer(env, n_worlds=1024)              # one render context for exactly 1024 worlds
    pixels = jax.jit(renderer)(states)                     # (1024, 84, 84, 3) uint8, camera 0, on the device

Settings (chosen against dm-control's 84x84 OpenGL pictures, mean |difference| per pixel; `RenderConfig`):
the skybox drawn (without it the background is black: 0.26 -> 0.017 for cheetah), shadows on, 3 x 3 rays per
pixel (OpenGL multisamples its edges), and every texture box-filtered over 5 texels before it goes into the
context: the ray tracer samples textures bilinearly without mipmaps, so the skybox's stars and the floor grid
come out sharper than OpenGL's minified textures (cheetah 0.0108 -> 0.0083). reacher_easy is seen from above,
where the ray tracer's specular highlight on the floor (which dm-control's OpenGL does not show) is the largest
difference: its preset turns specular off (0.08 -> 0.037).

What differs from dm-control's pictures: no reflections (the floor's `reflectance` is not ray-traced: the
mirrored legs of cheetah / walker and cartpole's mirrored pole are missing), no tendons (ball_in_cup's string
is not drawn), softer OpenGL edges. Needs the `warp-lang` package (``pip install 'ambs_jax[mjx]'``); on a
machine without a GPU Warp runs on its CPU device.
"""
from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


class WarpUnavailableError(ImportError):
    """The mjx backend's Warp renderer / physics cannot run here: warp-lang is missing, or mujoco and mujoco-mjx
    come from different releases. The message says what to install."""


WARP_HINT = ("the mjx backend renders with MJX's Warp ray tracer, which needs the warp-lang package: "
             "pip install 'ambs_jax[mjx]' (or pip install 'mujoco-mjx[warp]')")


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    size: int = 84  # square frames, as dm-control's 84 x 84
    camera: int = 0
    samples_per_pixel: int = 3  # n x n rays per pixel (anti-aliasing)
    shadows: bool = True
    skybox: bool = True
    specular: bool = True
    texture_filter: int = 5  # box filter width in texels applied to every texture (1 = off)


TASK_RENDER = {"reacher_easy": {"specular": False}}  # per-task presets (see the module docstring)


def render_config(task: str, **overrides) -> RenderConfig:
    """The task's preset with `overrides` on top; an override of None keeps the preset's value."""
    given = {k: v for k, v in overrides.items() if v is not None}
    return RenderConfig(**{**TASK_RENDER.get(task, {}), **given})


# mujoco-mjx 3.17 came before mujoco 4.0 (no mjx 4.0 exists) and steps / renders with it; every other pair must
# share the major.minor release
_MJX_PAIRS = {(3, 17): {(3, 17), (4, 0)}}


def _release(version: str) -> tuple[int, int]:
    major, minor = version.split(".")[:2]
    return int(major), int(minor)


def version_pair_error(mujoco_version: str, mjx_version: str) -> str | None:
    """None when mujoco-mjx `mjx_version` can read MuJoCo `mujoco_version`'s model, else what to install.

    MJX's Warp code reads MuJoCo's model fields directly; with a mujoco from another release it fails deep
    inside `put_model` (mujoco 4.2.0 with mujoco-mjx 4.1.0: no attribute 'nefm0dof')."""
    try:
        have, mjx = _release(mujoco_version), _release(mjx_version)
    except ValueError:
        return None  # a version string this cannot read (a source build): let MJX itself decide
    if have in _MJX_PAIRS.get(mjx, {mjx}):
        return None
    return (f"mujoco {mujoco_version} and mujoco-mjx {mjx_version} do not match: MJX's Warp renderer and physics "
            "read the model of the MuJoCo release they were made with; install the pair together, e.g. "
            f"pip install 'mujoco=={mjx_version}' (or pip install -e '.[mjx]' in a fresh environment, whose "
            "bounds pick a matching pair)")


def _installed_versions() -> tuple[str, str] | None:
    from importlib import metadata

    try:
        return metadata.version("mujoco"), metadata.version("mujoco-mjx")
    except metadata.PackageNotFoundError:
        return None  # not installed from wheels: nothing to compare


def require_warp():
    try:
        import warp
    except ImportError as e:
        raise WarpUnavailableError(WARP_HINT) from e
    if (versions := _installed_versions()) and (mismatch := version_pair_error(*versions)):
        raise WarpUnavailableError(mismatch)
    # no start-up banner or per-kernel build lines in the run's output (warp >= 1.10: log_level; before: quiet)
    if hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = max(getattr(warp.config, "log_level", 0), warp.LOG_WARNING)
    else:
        warp.config.quiet = True


def warp_error() -> str | None:
    """None when the renderer can run, else the message saying how to install it (for command-line tools)."""
    try:
        require_warp()
    except ImportError as e:
        return str(e)
    return None


def filtered_textures(mj_model, width: int):
    """A copy of `mj_model` whose textures are box-filtered over `width` texels (each skybox face on its own),
    the stand-in for OpenGL's mipmapped minification. Only the renderer sees it; the physics never reads it."""
    from scipy.ndimage import uniform_filter
    import mujoco

    m = copy.copy(mj_model)
    if width <= 1:
        return m
    skybox = int(mujoco.mjtTexture.mjTEXTURE_SKYBOX)
    for t in range(m.ntex):
        h, w, c, adr = (int(m.tex_height[t]), int(m.tex_width[t]), int(m.tex_nchannel[t]), int(m.tex_adr[t]))
        if adr < 0 or h * w == 0:
            continue
        img = m.tex_data[adr:adr + h * w * c].reshape(h, w, c).astype(np.float32)
        faces = h // w if (int(m.tex_type[t]) == skybox and h % w == 0) else 1  # a cube's faces, stacked
        parts = np.split(img, faces, axis=0)
        out = np.concatenate([uniform_filter(p, size=(width, width, 1), mode="nearest") for p in parts], axis=0)
        m.tex_data[adr:adr + h * w * c] = np.clip(np.rint(out), 0, 255).astype(np.uint8).ravel()
    return m


def light_poses(mj_model, d):
    """World positions and unit directions of the model's lights, (nlight, 3) each, from a data whose kinematics
    and subtree centres of mass are current (MuJoCo's camlight stage for lights, by each light's mode)."""
    import mujoco

    mm = mj_model
    if mm.nlight == 0:
        return jnp.zeros((0, 3), jnp.float32), jnp.zeros((0, 3), jnp.float32)
    modes = mujoco.mjtCamLight
    pos, dirs = [], []
    for i in range(mm.nlight):
        b, mode, target = int(mm.light_bodyid[i]), int(mm.light_mode[i]), int(mm.light_targetbodyid[i])
        rot = d.xmat[b]
        fixed_pos = d.xpos[b] + rot @ jnp.asarray(mm.light_pos[i], jnp.float32)
        if mode == int(modes.mjCAMLIGHT_TRACK):  # follows the body's position, keeps its world offset
            p, u = d.xpos[b] + jnp.asarray(mm.light_pos0[i], jnp.float32), jnp.asarray(mm.light_dir0[i], jnp.float32)
        elif mode == int(modes.mjCAMLIGHT_TRACKCOM):  # follows the subtree's centre of mass
            p = d.subtree_com[b] + jnp.asarray(mm.light_poscom0[i], jnp.float32)
            u = jnp.asarray(mm.light_dir0[i], jnp.float32)
        elif mode in (int(modes.mjCAMLIGHT_TARGETBODY), int(modes.mjCAMLIGHT_TARGETBODYCOM)) and target >= 0:
            aim = d.subtree_com[target] if mode == int(modes.mjCAMLIGHT_TARGETBODYCOM) else d.xpos[target]
            p, u = fixed_pos, aim - fixed_pos
        else:  # fixed in its body's frame
            p, u = fixed_pos, rot @ jnp.asarray(mm.light_dir[i], jnp.float32)
        pos.append(p)
        dirs.append(u / jnp.maximum(jnp.linalg.norm(u), 1e-12))
    return jnp.stack(pos).astype(jnp.float32), jnp.stack(dirs).astype(jnp.float32)


def _quat_mul(u, v):
    """Hamilton product of quaternions in MuJoCo's (w, x, y, z) order, over leading axes."""
    uw, ux, uy, uz = jnp.moveaxis(u, -1, 0)
    vw, vx, vy, vz = jnp.moveaxis(v, -1, 0)
    return jnp.stack([uw * vw - ux * vx - uy * vy - uz * vz, uw * vx + ux * vw + uy * vz - uz * vy,
                      uw * vy - ux * vz + uy * vw + uz * vx, uw * vz + ux * vy - uy * vx + uz * vw], axis=-1)


_CONTEXTS = []  # every render context made in this process, kept alive (see MJXRenderer)


class MJXRenderer:
    """Renders a batch of exactly `n_worlds` MJX worlds (an `mjx_env.EnvState` with a leading world axis) to
    (n_worlds, size, size, 3) uint8 RGB from `config.camera`. Call it inside jit; it is a pure function of the
    states (the render context is fixed at construction).

    The compiled program finds its Warp render context through a registry when it runs, asynchronously: a
    context freed before then fails the call ("FFI callback error: KeyError"), so every context made here is
    kept for the life of the process (one per pool in practice)."""

    def __init__(self, env, n_worlds: int, config: RenderConfig | None = None):
        require_warp()
        from mujoco import mjx

        self.env, self.n_worlds = env, int(n_worlds)
        self.config = cfg = config or render_config(env.task)
        if not 0 <= cfg.camera < env.mj_model.ncam:
            raise ValueError(f"camera {cfg.camera} does not exist: {env.task} has {env.mj_model.ncam} cameras")
        self.mj_model = filtered_textures(env.mj_model, cfg.texture_filter)
        self.model = mjx.put_model(self.mj_model, impl="warp")
        self.template = mjx.make_data(self.mj_model, impl="warp")
        # mujoco-mjx >= 4.1's ray tracer and BVH read geom orientations as quaternions (Warp data's geom_xquat),
        # 4.0's as matrices (geom_xmat): both are written, the quaternions as MuJoCo's kinematics makes them
        self._geom_xquat = hasattr(self.template._impl, "geom_xquat")
        self._geom_body = jnp.asarray(self.mj_model.geom_bodyid)
        self._geom_quat = jnp.asarray(self.mj_model.geom_quat, jnp.float32)
        self.context = mjx.create_render_context(
            self.mj_model, nworld=self.n_worlds, cam_res=(cfg.size, cfg.size), render_rgb=True, render_depth=False,
            cam_active=[cfg.camera], render_skybox=cfg.skybox, use_shadows=cfg.shadows,
            samples_per_pixel=cfg.samples_per_pixel, enable_specular=cfg.specular)
        _CONTEXTS.append(self.context)

    def _warp_data(self, d):
        """One world's Warp data: the template with the poses the ray tracer reads, from JAX data `d` whose
        position stage is current (mjx_env keeps it so after every step)."""
        from mujoco import mjx

        d = mjx.camlight(self.env.model, d)
        lx, ld = light_poses(self.mj_model, d)
        w = self.template.replace(geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat, cam_xpos=d.cam_xpos,
                                  cam_xmat=d.cam_xmat)
        impl = {"_impl.light_xpos": lx, "_impl.light_xdir": ld}
        if self._geom_xquat:  # body orientation times the geom's own, as mj_kinematics
            impl["_impl.geom_xquat"] = _quat_mul(d.xquat[self._geom_body], self._geom_quat)
        return w.tree_replace(impl)

    def __call__(self, states) -> jax.Array:
        from mujoco import mjx

        n = states.t.shape[0] if states.t.ndim else None
        if n != self.n_worlds:
            raise ValueError(f"this renderer was built for {self.n_worlds} worlds, got a batch of {n}")
        ctx = self.context.pytree()
        w = jax.vmap(self._warp_data)(states.data)
        w = jax.vmap(mjx.refit_bvh, in_axes=(None, 0, None))(self.model, w, ctx)
        rgb, _, _ = jax.vmap(mjx.render, in_axes=(None, 0, None))(self.model, w, ctx)
        img = mjx.get_rgb(ctx, 0, rgb)  # (N, H, W, 3) float32 in [0, 1]
        return jnp.clip(jnp.round(img * 255.0), 0, 255).astype(jnp.uint8).reshape(
            self.n_worlds, self.config.size, self.config.size, 3)


# -- natural-video background ("video" mode) on the device -------------------------------------------------------


def composite_video(pixels, background) -> jax.Array:
    """DBC's natural-video mask on the device: every pixel of `pixels` (..., H, W, 3) uint8 whose blue channel is
    strictly the largest (B > G and B > R; a tie keeps the pixel) becomes the background's pixel. `background`:
    (..., H, W) grayscale, put in all three channels (the dm-control path's clip frames are gray replicated over
    3 channels), or (..., H, W, 3) colour; uint8, same leading axes and size. Bit for bit
    `backgrounds.composite_mask` of the same frame and background frame (uint8 comparisons and a select: no
    arithmetic, so no rounding to match)."""
    pixels = jnp.asarray(pixels)
    background = jnp.asarray(background, pixels.dtype)
    if background.ndim == pixels.ndim - 1:
        background = background[..., None]
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    mask = (b > g) & (b > r)
    return jnp.where(mask[..., None], jnp.broadcast_to(background, pixels.shape), pixels)


def background_frames(clip, bg_frame) -> jax.Array:
    """Each world's background frame: `clip` (T, H, W[, 3]) uint8 on the device, indexed by the worlds' frame
    counters `bg_frame` (N,) int32 (`EnvState.bg_frame`) -> (N, H, W[, 3])."""
    return jnp.take(jnp.asarray(clip), jnp.asarray(bg_frame, jnp.int32), axis=0, mode="wrap")


def video_observation(pixels, states, clip) -> jax.Array:
    """Rendered `pixels` (N, H, W, 3) of worlds `states` with their video background composited (`clip` None:
    the pixels as they are)."""
    if clip is None:
        return pixels
    return composite_video(pixels, background_frames(clip, states.bg_frame))


def device_clip(background) -> np.ndarray:
    """The frames of a dm-control-backend `backgrounds.NaturalVideoBackground` as the clip array the device
    indexes: (T, H, W) uint8 when grayscale (its frames are one gray channel repeated three times: channel 0 is
    the frame exactly), else (T, H, W, 3). Host array; `jnp.asarray` it once to keep it on the device."""
    frames = np.asarray(background.frames)
    if frames.ndim == 4 and getattr(background, "grayscale", False):
        if not (np.array_equal(frames[..., 0], frames[..., 1]) and np.array_equal(frames[..., 0], frames[..., 2])):
            raise ValueError("a grayscale background's frames must repeat one channel three times")
        return np.ascontiguousarray(frames[..., 0])
    return np.ascontiguousarray(frames)
