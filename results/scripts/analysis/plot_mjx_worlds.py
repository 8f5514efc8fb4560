"""The mjx env alone with MuJoCo Warp's physics (the default on a GPU) at 1,024 / 4,096 / 8,192 worlds for the six
tasks (issue 11's table), gathered from the bench_env JSONs of sessions 18, 19, 20, 56 and 61. Every number is an
H100's. The four tasks with contacts first ran with one world's contact buffer shared by all (session 58); session
61 measured them again with the buffer sized for the call's worlds (the JSON named in RESIZED), and those rows
replace the old ones. A row is drawn faded and marked not valid if it still has the one-world buffer or a world
overflowed. Writes the PNG and a JSON that names each number's file and card.
usage: python results/scripts/analysis/plot_mjx_worlds.py [OUT_PREFIX (default results/env_mjx_worlds)]"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RES = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(RES.parent))
from ambs_jax.envs.tasks import PAPER_TASKS as TASKS  # noqa: E402
from ambs_jax.envs.mjx.env import has_contacts, load_model  # noqa: E402

SOURCES = ["raw/h100_20261216/env_mjx_warp.json", "raw/h200_20261216_s19/env_mjx_warp_1024.json",
           "raw/h100_20261216_s20/env_mjx_warp_8192.json", "raw/h100_20261221_s56/env_mjx_warp_8192.json",
           "raw/h100_20261221_s56/env_mjx_warp_1024.json"]
WORLDS = [1024, 4096, 8192]
# the tasks with contacts: these rates ran with MuJoCo Warp's contact arrays sized for one world and shared by all
# the worlds of a call (fixed in session 58), so they are of a lighter simulation; cartpole and reacher disable
# contacts and stand
ONE_WORLD_BUFFER = {t for t in TASKS if has_contacts(load_model(t))}
assert ONE_WORLD_BUFFER == {"cheetah_run", "walker_walk", "finger_spin", "ball_in_cup_catch"}, ONE_WORLD_BUFFER

# measured again with the contact buffer sized for the call's worlds (session 61; bench_env records Warp's overflow
# bits): these replace the one-world-buffer rows of the same task and world count, and are valid when no world
# overflowed
RESIZED = ["raw/h100_20261222_s61/env_mjx.json"]

table = {}  # (task, worlds) -> record
for src in SOURCES + RESIZED:
    d = json.loads((RES / src).read_text())
    for m in d["mjx"]:
        if m["worlds"] in WORLDS and m.get("physics") == "warp":
            key = (m["task"], m["worlds"])
            resized = src in RESIZED
            if key in table and (not resized or table[key]["valid"]):  # only a re-measure replaces a row
                raise AssertionError(f"{key} measured twice: {table[key]['file']} and {src}")
            table[key] = {"task": m["task"], "worlds": m["worlds"], "agent_steps_per_s": m["agent_steps_per_s"],
                          "ms_per_call": m["ms_per_call"], "card": d["device_kind"], "date": d["date"][:10],
                          "file": "results/" + src, "overflow_worlds": m.get("overflow_worlds"),
                          "valid": (m["task"] not in ONE_WORLD_BUFFER or resized) and not m.get("overflow_worlds")}
missing = [(t, w) for t in TASKS for w in WORLDS if (t, w) not in table]
assert not missing, f"not measured: {missing}"

fig, ax = plt.subplots(figsize=(11, 4.6))
width = 0.27
for j, w in enumerate(WORLDS):
    for i, t in enumerate(TASKS):
        r = table[(t, w)]
        v = r["agent_steps_per_s"] / 1e3
        h200 = "H200" in r["card"]
        ax.bar(i + (j - 1) * width, v, width, color=f"C{j}", hatch="//" if h200 else None, edgecolor="white",
               alpha=1.0 if r["valid"] else 0.3, label=f"{w:,} worlds" if i == 0 else None)
        ax.text(i + (j - 1) * width, v + 1.5, f"{v:.0f}", ha="center", fontsize=8, alpha=1.0 if r["valid"] else 0.5)
if any("H200" in r["card"] for r in table.values()):
    ax.bar(0, 0, 0, color="grey", hatch="//", edgecolor="white", label="measured on an H200 (the rest: H100)")
invalid = [t for t in TASKS if not all(table[(t, w)]["valid"] for w in WORLDS)]
ax.set_xticks(range(len(TASKS)), ["\n".join(t.rsplit("_", 1)) + ("\n(faded: not valid)" if t in invalid else "")
                                   for t in TASKS], fontsize=9)
ax.set_ylabel("thousand agent steps / s")
ax.set_ylim(0, 1.25 * max(r["agent_steps_per_s"] for r in table.values()) / 1e3)
ax.legend(fontsize=9, loc="upper left", ncol=4)
dates = sorted({r["date"] for r in table.values()})
dates = ", ".join(dates[:-1]) + " and " + dates[-1] if len(dates) > 1 else dates[0]
resized = [t.rsplit("_", 1)[0] for t in TASKS
           if any(table[(t, w)]["file"].removeprefix("results/") in RESIZED for w in WORLDS)]
ax.set_title("mjx env alone, MuJoCo Warp physics + 84x84 ray-traced frame (3x3 rays, shadows) + frame stack; "
             f"median of 3 windows\n(experiments.bench_env; {dates}; jax 0.11.2, mujoco 4.0.1, "
             "mujoco-mjx 3.17.0, warp-lang 1.18.0)"
             + (f"\n{', '.join(resized)}: contact buffer sized for the call's worlds (session 61), no world overflowed"
                if resized and not invalid else "") + ("\nfaded, not valid: measured with MuJoCo Warp's contact "
                                                       "buffer for ONE world shared by all (session 58), or a world "
                                                       "overflowed; to be measured again" if invalid else ""),
             fontsize=10)
fig.tight_layout()
prefix = Path(sys.argv[1]) if len(sys.argv) > 1 else RES / "env_mjx_worlds"
fig.savefig(prefix.with_suffix(".png"), dpi=110)
rows = [table[(t, w)] for t in TASKS for w in WORLDS]
summary = {"what": __doc__.split("\nusage")[0], "rows": rows}
prefix.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
print("wrote", prefix.with_suffix(".png"), "and", prefix.with_suffix(".json"))
for t in TASKS:
    cells = (f"{w:>5}: {table[(t, w)]['agent_steps_per_s']:>9,.0f} ({table[(t, w)]['card'].split()[1]})"
             for w in WORLDS)
    print(f"{t:18s}", "  ".join(cells))
