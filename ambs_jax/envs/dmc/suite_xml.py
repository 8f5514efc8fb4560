"""The suite's models recoloured for the blue mask ('video' mode): grey or bluer floors, a plain blue sky, body
colours that are never blue-dominant; and loading a suite env from the recoloured XML.
"""
from __future__ import annotations

import importlib
import importlib.util
import xml.etree.ElementTree as ET
from typing import Sequence
from ambs_jax.envs.dmc.sources import GREY_FLOOR_DOMAINS



# --------------------------------------------------------------------------
# Suite models recoloured for the blue mask ("video" mode)
# --------------------------------------------------------------------------

_GREY_GRID = {"rgb1": ".1 .1 .1", "rgb2": ".2 .2 .2", "markrgb": ".15 .15 .15"}
_BLUE_GRID = {"rgb1": ".1 .1 .4", "rgb2": ".2 .2 .8", "markrgb": ".1 .1 .4"}
# A plain blue sky, blue-dominant everywhere (B - G >= 0.2) and without the white stars.
_MASK_SKY = {"builtin": "gradient", "rgb1": ".4 .6 .8", "rgb2": "0 0 .3", "mark": "none"}


def _parse_floats(text: str) -> list[float]:
    return [float(x) for x in text.split()]


def _fmt(vals: Sequence[float]) -> str:
    return " ".join(f"{v:g}" for v in vals)


def _recolour_tree(root: ET.Element, domain: str) -> bool:
    changed = False
    for tex in root.iter("texture"):
        if tex.get("name") == "grid" or tex.get("type") == "skybox":
            new = _MASK_SKY if tex.get("type") == "skybox" else (
                _GREY_GRID if domain in GREY_FLOOR_DOMAINS else _BLUE_GRID)
            if tex.get("type") == "skybox" and tex.get("file") is not None:
                continue  # an image skybox: leave it
            for k, v in new.items():
                tex.set(k, v)
            changed = True
    for el in root.iter("spatial"):
        if el.get("rgba") is None and el.get("material") is None:
            el.set("rgba", ".7 .5 .3 1")  # default grey tendons (ball_in_cup's string) -> orange
            changed = True
    for el in root.iter():
        if el.tag == "material" and el.get("name") == "grid":
            continue  # the floor
        rgba = el.get("rgba")
        if rgba is None or el.tag not in ("material", "geom", "site"):
            continue
        v = _parse_floats(rgba)
        if len(v) >= 3 and v[2] > v[0] and v[2] > v[1]:
            v[0], v[2] = v[2], v[0]  # blue-dominant body/decoration -> orange-ish (swap R and B)
            el.set("rgba", _fmt(v))
            changed = True
    return changed


def recolour_model_xml(xml, assets: dict, domain: str):
    """``(xml, assets)`` of a suite model recoloured for the ``B > G and B > R`` mask.

    Floor texture ``grid``: grey for `GREY_FLOOR_DOMAINS` (kept by the mask),
    bluer for the others (replaced); skybox: a star-less blue gradient
    (replaced); every other blue-dominant material/geom/site colour (e.g. the
    suite's blue ``decoration``) has R and B swapped (``.3 .5 .7`` -> ``.7 .5 .3``,
    orange) and uncoloured spatial tendons become orange, so the body and
    decorations are never replaced (only anti-aliased 1-pixel edges, blends of
    body and sky, can be).  ``assets`` is not
    modified; a new dict is returned.
    """
    def edit(data):
        raw = data.encode() if isinstance(data, str) else data
        try:
            root = ET.fromstring(raw)
        except ET.ParseError:
            return data
        if not _recolour_tree(root, domain):
            return data
        out = ET.tostring(root, encoding="utf-8")
        return out.decode() if isinstance(data, str) else out

    new_assets = {k: (edit(v) if str(k).endswith(".xml") else v) for k, v in assets.items()}
    return edit(xml), new_assets


def load_suite_env(domain: str, task: str, task_kwargs: dict | None = None, recolour: bool = False):
    """``dm_control.suite.load(domain, task)``; with ``recolour`` the model XML
    is first passed through `recolour_model_xml`.

    The suite's task functions build ``Physics.from_xml_string(*get_model_and_assets())``
    from their domain module; that function is wrapped for the duration of the
    call, so the task, its time limit and its Environment are exactly the suite's.
    """
    from ambs_jax.envs.tasks import suite_module  # noqa: PLC0415  (sets the GL backend first)

    suite = suite_module()
    if not recolour:
        return suite.load(domain, task, task_kwargs=task_kwargs)
    module = getattr(suite, "_DOMAINS", {}).get(domain) or importlib.import_module(f"dm_control.suite.{domain}")
    original = getattr(module, "get_model_and_assets", None)
    if original is None:
        raise ValueError(f"cannot recolour the {domain!r} model: dm_control.suite.{domain} has no "
                         "get_model_and_assets()")
    calls = []

    def recoloured(*args, **kwargs):
        xml, assets = original(*args, **kwargs)
        calls.append(1)
        return recolour_model_xml(xml, assets, domain)

    module.get_model_and_assets = recoloured
    try:
        env = suite.load(domain, task, task_kwargs=task_kwargs)
    finally:
        module.get_model_and_assets = original
    if not calls:
        raise ValueError(f"cannot recolour the {domain}_{task} model: its task function does not call "
                         f"dm_control.suite.{domain}.get_model_and_assets()")
    return env
