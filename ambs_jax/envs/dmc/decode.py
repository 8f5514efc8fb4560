"""Decoding background clips into uint8 frames (PyAV, else OpenCV; image folders), with an in-memory LRU cache and
an optional .npy cache on disk.
"""
from __future__ import annotations

import collections
import hashlib
import importlib
import importlib.util
import os
from pathlib import Path

import numpy as np
from ambs_jax.envs.dmc.sources import IMAGE_EXTS, PIP_HINT_VIDEO, BackgroundSourceError, Clip


# Budget of the in-memory cache of decoded clips.
CACHE_BYTES = 1 << 30


_CACHE: "collections.OrderedDict[tuple, np.ndarray]" = collections.OrderedDict()
_CACHE_USED = [0]


def _cache_get(key):
    arr = _CACHE.get(key)
    if arr is not None:
        _CACHE.move_to_end(key)
    return arr


def _cache_put(key, arr: np.ndarray) -> None:
    if arr.nbytes > CACHE_BYTES:
        return
    _CACHE[key] = arr
    _CACHE_USED[0] += arr.nbytes
    while _CACHE_USED[0] > CACHE_BYTES and _CACHE:
        _, old = _CACHE.popitem(last=False)
        _CACHE_USED[0] -= old.nbytes


def clear_cache() -> None:
    _CACHE.clear()
    _CACHE_USED[0] = 0


def _to_gray(frames: np.ndarray) -> np.ndarray:
    f = frames.astype(np.float32)
    g = 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
    g = np.clip(np.rint(g), 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def resize_frame(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or img.shape[:2] == tuple(size):
        return img
    from PIL import Image  # noqa: PLC0415

    h, w = size
    return np.asarray(Image.fromarray(img).resize((w, h), Image.BICUBIC))


def _decode_av(path: str, size, max_frames) -> list[np.ndarray]:
    import av  # noqa: PLC0415

    try:
        container = av.open(path)
    except Exception as e:  # noqa: BLE001  (av raises several error types)
        raise BackgroundSourceError(f"cannot read video file {path!r}: {e}") from e
    frames: list[np.ndarray] = []
    with container:
        if not container.streams.video:
            raise BackgroundSourceError(f"video file {path!r} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        kw = {"format": "rgb24"}
        if size is not None:
            kw.update(height=int(size[0]), width=int(size[1]), interpolation="BICUBIC")
        try:
            for fr in container.decode(stream):
                try:
                    frames.append(fr.to_ndarray(**kw))
                except (TypeError, ValueError):  # older PyAV: no interpolation name
                    kw.pop("interpolation", None)
                    frames.append(fr.to_ndarray(**kw))
                if max_frames is not None and len(frames) >= max_frames:
                    break
        except BackgroundSourceError:
            raise
        except Exception as e:  # noqa: BLE001
            if not frames:
                raise BackgroundSourceError(f"cannot decode video file {path!r}: {e}") from e
    return frames


def _decode_cv2(path: str, size, max_frames) -> list[np.ndarray]:
    import cv2  # noqa: PLC0415

    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise BackgroundSourceError(f"cannot read video file {path!r} (OpenCV could not open it)")
    frames: list[np.ndarray] = []
    try:
        while max_frames is None or len(frames) < max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if size is not None:
                rgb = cv2.resize(rgb, (int(size[1]), int(size[0])), interpolation=cv2.INTER_CUBIC)
            frames.append(rgb)
    finally:
        cap.release()
    return frames


def _video_decoder():
    if importlib.util.find_spec("av") is not None:
        return _decode_av
    if importlib.util.find_spec("cv2") is not None:
        return _decode_cv2
    raise BackgroundSourceError(f"decoding background videos needs PyAV or OpenCV: {PIP_HINT_VIDEO}")


def _decode_frames_dir(path: str, size, max_frames) -> list[np.ndarray]:
    from PIL import Image  # noqa: PLC0415

    files = sorted(f for f in os.listdir(path) if os.path.splitext(f)[1].lower() in IMAGE_EXTS)
    if max_frames is not None:
        files = files[:max_frames]
    frames = []
    for f in files:
        full = os.path.join(path, f)
        try:
            with Image.open(full) as im:
                im = im.convert("RGB")
                if size is not None:
                    im = im.resize((int(size[1]), int(size[0])), Image.BICUBIC)
                frames.append(np.asarray(im))
        except Exception as e:  # noqa: BLE001
            raise BackgroundSourceError(f"cannot read frame image {full!r}: {e}") from e
    return frames


def load_clip(clip: Clip, size: tuple[int, int] | None = None, grayscale: bool = False,
              max_frames: int | None = None, cache_dir: str | os.PathLike | None = None) -> np.ndarray:
    """Decode a clip to a ``(T, H, W, 3)`` uint8 array (resized to ``size=(H, W)``;
    grayscale replicated over the 3 channels).  Cached in memory, and on disk in
    ``cache_dir`` if given.  Raises `BackgroundSourceError` if unreadable or empty."""
    size = None if size is None else (int(size[0]), int(size[1]))
    if clip.kind == "array":
        frames = clip.array[:max_frames] if max_frames is not None else clip.array
        if size is not None and frames.shape[1:3] != size:
            frames = np.stack([resize_frame(f, size) for f in frames])
        return _to_gray(frames) if grayscale else frames

    try:
        st = os.stat(clip.path)
    except OSError as e:
        raise BackgroundSourceError(f"background clip {clip.path!r} is not readable: {e}") from e
    key = (clip.key, size, bool(grayscale), max_frames, st.st_mtime_ns, st.st_size)
    cached = _cache_get(key)
    if cached is not None:
        return cached
    npy = None
    if cache_dir is not None:
        digest = hashlib.sha1(repr(key).encode()).hexdigest()[:20]
        npy = Path(os.path.expanduser(os.fspath(cache_dir))) / f"{clip.name}-{digest}.npy"
        if npy.is_file():
            arr = np.load(npy)
            _cache_put(key, arr)
            return arr

    if clip.kind == "file":
        frames = _video_decoder()(clip.path, size, max_frames)
    elif clip.kind == "frames":
        frames = _decode_frames_dir(clip.path, size, max_frames)
    else:
        raise BackgroundSourceError(f"unknown clip kind {clip.kind!r}")
    if not frames:
        raise BackgroundSourceError(f"background clip {clip.path!r} yielded no frames")
    arr = np.ascontiguousarray(np.stack(frames).astype(np.uint8, copy=False))
    if grayscale:
        arr = _to_gray(arr)
    _cache_put(key, arr)
    if npy is not None:
        npy.parent.mkdir(parents=True, exist_ok=True)
        tmp = npy.with_suffix(".tmp.npy")
        np.save(tmp, arr)
        os.replace(tmp, npy)
    return arr


def probe_clip(clip: Clip) -> None:
    """Cheap early check that a clip can be opened (no full decode)."""
    if clip.kind != "file":
        return
    if not os.access(clip.path, os.R_OK):
        raise BackgroundSourceError(f"cannot read video file {clip.path!r}")
    if importlib.util.find_spec("av") is not None:
        import av  # noqa: PLC0415

        try:
            with av.open(clip.path) as c:
                if not c.streams.video:
                    raise BackgroundSourceError(f"video file {clip.path!r} has no video stream")
        except BackgroundSourceError:
            raise
        except Exception as e:  # noqa: BLE001
            raise BackgroundSourceError(f"cannot read video file {clip.path!r}: {e}") from e
    else:
        _video_decoder()
