"""The two background modes on dm-control frames (docs/SPEC.md §5): DBC's natural-video mask ('video') and the
Distracting-Control skybox ('davis'), and the factories that build a training / evaluation pair.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from ambs_jax.envs.dmc.decode import load_clip, probe_clip, resize_frame
from ambs_jax.envs.dmc.sources import (BACKGROUND_MODES, BackgroundSourceError, Clip, check_disjoint, check_split,
                                       resolve_source)
from ambs_jax.envs.dmc.suite_xml import load_suite_env


# --------------------------------------------------------------------------
# Compositing ("video" mode)
# --------------------------------------------------------------------------


def blue_mask(frame: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: pixels whose blue channel is strictly the largest."""
    r, g, b = frame[..., 0], frame[..., 1], frame[..., 2]
    return (b > g) & (b > r)


def composite_mask(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """New frame: ``background`` where `blue_mask` (B > G and B > R), else ``frame``."""
    return np.where(blue_mask(frame)[..., None], background, frame)


# --------------------------------------------------------------------------
# Backgrounds
# --------------------------------------------------------------------------


class _Background:
    mode = ""
    recolour_model = False
    uses_skybox = False

    def __init__(self, clips: Sequence[Clip], split: str, seed: int):
        if not clips:
            raise BackgroundSourceError("background source has no clips")
        self.clips = list(clips)
        self.split = check_split(split)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    # hooks used by DMCEnv ---------------------------------------------------

    def load_env(self, domain: str, task: str, task_kwargs: dict | None = None):
        """The dm_control environment this background needs (recoloured for "video")."""
        return load_suite_env(domain, task, task_kwargs, recolour=self.recolour_model)

    def attach(self, model, domain: str) -> None:  # noqa: B027  (optional hook)
        """Prepare a freshly built MjModel (before any renderer is made)."""

    def sync(self, model, renderers: Iterable) -> None:  # noqa: B027
        """Push the current background into the model / renderers before a render."""

    def composite(self, frame: np.ndarray) -> np.ndarray:
        return frame

    def __repr__(self) -> str:
        names = ", ".join(c.name for c in self.clips[:4]) + (", ..." if len(self.clips) > 4 else "")
        return f"{type(self).__name__}(mode={self.mode!r}, split={self.split!r}, clips=[{names}], seed={self.seed})"


class NaturalVideoBackground(_Background):
    """DBC natural-video background: B-dominant pixels replaced by one long video.

    ``frames`` is ``(N, image_size, image_size, 3)`` uint8: up to ``max_frames``
    frames concatenated from the clips in a shuffled order (seeded).  The index
    starts at random, advances by one per observation (`reset` and `step`) and
    wraps around; `reset` does not rewind it.
    """

    mode = "video"
    recolour_model = True

    def __init__(self, clips: Sequence[Clip], split: str = "train", seed: int = 0, grayscale: bool = True,
                 max_frames: int = 1000, image_size: int = 84, cache_dir=None):
        super().__init__(clips, split, seed)
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        self.grayscale = bool(grayscale)
        self.image_size = int(image_size)
        parts, total = [], 0
        for i in self._rng.permutation(len(self.clips)):
            arr = load_clip(self.clips[i], (self.image_size, self.image_size), self.grayscale,
                            max_frames - total, cache_dir)
            parts.append(arr)
            total += len(arr)
            if total >= max_frames:
                break
        self.frames = np.ascontiguousarray(np.concatenate(parts)[:max_frames])
        self.index = int(self._rng.integers(len(self.frames)))
        self._resized: dict[int, tuple[int, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def next_frame(self) -> np.ndarray:
        """Advance by one frame (wrapping) and return it."""
        self.index = (self.index + 1) % len(self.frames)
        return self.frames[self.index]

    def current_frame(self, size: int | None = None) -> np.ndarray:
        f = self.frames[self.index]
        if size is None or size == f.shape[0]:
            return f
        hit = self._resized.get(size)
        if hit is None or hit[0] != self.index:
            hit = (self.index, resize_frame(f, (size, size)))
            self._resized[size] = hit
        return hit[1]

    def reset(self, rng=None) -> None:
        """New episode: one more frame (the index is NOT rewound)."""
        self.next_frame()

    def step(self) -> None:
        self.next_frame()

    def composite(self, frame: np.ndarray) -> np.ndarray:
        return composite_mask(frame, self.current_frame(frame.shape[0]))

    def state_dict(self) -> dict:
        return {"index": int(self.index)}

    def load_state_dict(self, state: dict) -> None:
        self.index = int(state["index"]) % len(self.frames)


_TOP_DOWN_DOMAINS = ("reacher",)


def davis_ground_plane_alpha(domain: str) -> float:
    """Ground-plane alpha Distracting Control uses with background videos."""
    if domain == "reacher":
        return 0.0
    if domain in ("walker", "cheetah"):
        return 1.0
    return 0.3


class SkyboxVideoBackground(_Background):
    """Distracting-Control background: a colour video played in the skybox texture.

    At `reset` a random clip, start frame and direction (+1/-1) are drawn; each
    `step` moves one frame, bouncing at both ends.  Clips are decoded at
    ``texture_size`` x ``texture_size`` on first use and cached.
    """

    mode = "davis"
    uses_skybox = True

    def __init__(self, clips: Sequence[Clip], split: str = "train", seed: int = 0, grayscale: bool = False,
                 max_frames: int = 1000, texture_size: int = 128, ground_plane_alpha: float | None = None,
                 cache_dir=None):
        super().__init__(clips, split, seed)
        if texture_size < 1:
            raise ValueError(f"texture_size must be >= 1, got {texture_size}")
        self.grayscale = bool(grayscale)
        self.max_frames = int(max_frames)
        self.texture_size = int(texture_size)
        self.ground_plane_alpha = ground_plane_alpha
        self.cache_dir = cache_dir
        for c in self.clips:
            probe_clip(c)
        self.clip_index = 0
        self.frame_index = 0
        self.direction = 1
        self._frames: np.ndarray | None = None
        self._attached: dict[int, tuple] = {}  # id(model) -> (model, tex_id, adr, nchannel)
        self._domain: str | None = None

    def _load(self, i: int) -> np.ndarray:
        s = self.texture_size
        return load_clip(self.clips[i], (s, s), self.grayscale, self.max_frames, self.cache_dir)

    @property
    def frames(self) -> np.ndarray:
        if self._frames is None:
            self._frames = self._load(self.clip_index)
        return self._frames

    def reset(self, rng=None) -> None:
        """Random clip, start frame and direction."""
        rng = self._rng if rng is None else rng
        self.clip_index = int(rng.integers(len(self.clips)))
        self._frames = self._load(self.clip_index)
        self.frame_index = int(rng.integers(len(self._frames)))
        self.direction = int(rng.choice([-1, 1]))

    def step(self) -> None:
        """One frame on, bouncing at the ends (ping-pong, no repeated end frames)."""
        n = len(self.frames)
        if n == 1:
            return
        nxt = self.frame_index + self.direction
        if nxt < 0 or nxt >= n:
            self.direction = -self.direction
            nxt = self.frame_index + self.direction
        self.frame_index = nxt

    def current_texture(self) -> np.ndarray:
        """The ``(texture_size, texture_size, 3)`` image written to the skybox.

        Mirrored left-right, so that the side-view cameras (which see a cube face
        from inside) show the video the right way round; flipped upside down
        instead for the top-down reacher camera (which sees the bottom face)."""
        f = self.frames[self.frame_index]
        return f[::-1] if self._domain in _TOP_DOWN_DOMAINS else f[:, ::-1]

    # MuJoCo ---------------------------------------------------------------

    def attach(self, model, domain: str) -> None:
        import mujoco  # noqa: PLC0415  (the GL backend is chosen by DMCEnv before)

        tex_id = -1
        for i in range(model.ntex):
            if model.tex_type[i] == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
                tex_id = i
                break
        if tex_id < 0:
            raise ValueError(f"'davis' backgrounds need a skybox texture; the {domain!r} model has none")
        s, nc = self.texture_size, int(model.tex_nchannel[tex_id])
        capacity = int(model.tex_width[tex_id]) * int(model.tex_height[tex_id])
        if s * s > capacity:
            raise ValueError(f"texture_size {s} too large for the {domain!r} skybox "
                             f"({model.tex_width[tex_id]}x{model.tex_height[tex_id]})")
        # One square image for all six faces (a skybox whose height equals its width).
        model.tex_width[tex_id] = s
        model.tex_height[tex_id] = s
        alpha = davis_ground_plane_alpha(domain) if self.ground_plane_alpha is None else float(self.ground_plane_alpha)
        grid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "grid")
        if grid >= 0:
            model.mat_rgba[grid, 3] = alpha
        self._attached = {id(model): (model, tex_id, int(model.tex_adr[tex_id]), nc)}  # only the latest model
        self._domain = domain
        self._write(model)

    def _write(self, model) -> tuple:
        entry = self._attached.get(id(model))
        if entry is None or entry[0] is not model:
            if getattr(self, "_domain", None) is None:
                raise RuntimeError("SkyboxVideoBackground.sync: call attach(model, domain) first")
            self.attach(model, self._domain)  # the physics was rebuilt
            entry = self._attached[id(model)]
        _, tex_id, adr, nc = entry
        tex = self.current_texture()
        s = self.texture_size
        view = model.tex_data[adr:adr + s * s * nc].reshape(s, s, nc)
        view[..., :3] = tex
        if nc == 4:
            view[..., 3] = 255
        return entry

    def sync(self, model, renderers: Iterable) -> None:
        """Write the current frame into ``model.tex_data`` and re-upload it to each
        ``mujoco.Renderer``'s context (renderers made later read it from the model)."""
        import mujoco  # noqa: PLC0415

        _, tex_id, _, _ = self._write(model)
        for r in renderers:
            gl = getattr(r, "_gl_context", None)
            if gl is not None:
                gl.make_current()
            mujoco.mjr_uploadTexture(model, r._mjr_context, tex_id)

    def state_dict(self) -> dict:
        return {"rng": self._rng.bit_generator.state, "clip_index": self.clip_index,
                "frame_index": self.frame_index, "direction": self.direction}

    def load_state_dict(self, state: dict) -> None:
        self._rng.bit_generator.state = state["rng"]
        self.clip_index = int(state["clip_index"])
        self._frames = None
        self.frame_index = int(state["frame_index"])
        self.direction = int(state["direction"])


# --------------------------------------------------------------------------
# Factories
# --------------------------------------------------------------------------


def make_background(mode: str | None, split: str = "train", source=None, seed: int = 0, *,
                    grayscale: bool | None = None, max_frames: int = 1000, image_size: int = 84,
                    texture_size: int = 128, videos: Sequence[str] | None = None,
                    ground_plane_alpha: float | None = None, cache_dir=None):
    """One background for one environment, or ``None`` for mode ``"none"``.

    ``grayscale`` defaults to True for ``"video"`` (DBC) and False for
    ``"davis"`` (colour).  See the module docstring for ``source``.
    """
    mode = "none" if mode is None else str(mode).lower()
    if mode not in BACKGROUND_MODES:
        raise ValueError(f"background mode must be one of {BACKGROUND_MODES}, got {mode!r}")
    if mode == "none":
        return None
    clips = resolve_source(source, split, videos)
    if mode == "video":
        return NaturalVideoBackground(clips, split, seed, grayscale=True if grayscale is None else grayscale,
                                      max_frames=max_frames, image_size=image_size, cache_dir=cache_dir)
    return SkyboxVideoBackground(clips, split, seed, grayscale=False if grayscale is None else grayscale,
                                 max_frames=max_frames, texture_size=texture_size,
                                 ground_plane_alpha=ground_plane_alpha, cache_dir=cache_dir)


_SAME = object()


def make_backgrounds(mode: str | None, train_source=None, eval_source=_SAME, seed: int = 0, *,
                     eval_seed: int | None = None, allow_overlap: bool = False,
                     train_videos: Sequence[str] | None = None, eval_videos: Sequence[str] | None = None, **kw):
    """``(train_background, eval_background)`` with disjoint clips (or ``(None, None)``).

    ``eval_source`` defaults to the offline eval clips when ``train_source`` is
    None and to the same DAVIS root (its ``val`` list) for a DAVIS root; for a
    glob of videos it must be given.  Overlap raises `BackgroundOverlapError`
    unless ``allow_overlap``.  ``eval_seed`` defaults to ``seed + 10_000``.
    """
    mode = "none" if mode is None else str(mode).lower()
    if mode not in BACKGROUND_MODES:
        raise ValueError(f"background mode must be one of {BACKGROUND_MODES}, got {mode!r}")
    if mode == "none":
        return None, None
    tr_clips = resolve_source(train_source, "train", train_videos)  # a bad training source is named first
    if eval_source is _SAME:
        if train_source is None or (isinstance(train_source, (str, os.PathLike))
                                    and Path(os.path.expanduser(os.fspath(train_source))).is_dir()):
            eval_source = train_source
        else:
            raise BackgroundSourceError(
                f"--eval-background-source is required with --background-source {train_source!r} "
                f"({len(tr_clips)} training clip{'s' if len(tr_clips) != 1 else ''}): give held-out clips, e.g. "
                "the Kinetics '.../val/driving_car/*.mp4' glob for a '.../train/driving_car/*.mp4' training glob "
                "(in Python: make_backgrounds(..., eval_source=...))"
            )
    ev_clips = resolve_source(eval_source, "eval", eval_videos)
    check_disjoint(tr_clips, ev_clips, allow_overlap)
    train = make_background(mode, "train", tr_clips, seed, **kw)
    ev = make_background(mode, "eval", ev_clips, seed + 10_000 if eval_seed is None else eval_seed, **kw)
    return train, ev
