"""Look at the contacts: bird's-eye contact sheets of a sample of each kind, replayed from SUMO.

``risk-plugin contacts EVAL_DIR ...`` reads the contacts that ``traffic-eval`` recorded in each
net's run summary (:mod:`risk_plugin.sim.contacts`), picks up to ``per_kind`` first contacts of
each kind (seeded), and replays each net's SUMO run headless to the step of each picked contact:
SUMO is deterministic and, without a reaction, the plugin changes no vehicle's motion, so the
replay shows the traffic exactly as it was when the contact was seen. The replay checks that both
vehicles are where the contact says (a tile says so when they are not). Each tile is the lanes and
junction shapes of the net around the contact, every vehicle's footprint, the two vehicles of the
contact in colour with their velocity, and the contact's kind, classes, relative speed, overlap and
who saw it. Writes ``OUT/contacts.md`` (the kinds table and the sheets) and one PNG per kind.
"""
from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from risk_plugin.errors import UserError
from risk_plugin.files import atomic_write_text, check_output_dir
from risk_plugin.sim.contacts import KINDS, contact_kinds_markdown, contact_kinds_table, first_contacts

VIEW_HALF_M = 18.0


@dataclass(frozen=True)
class PickedContact:
    eval_dir: Path
    net: str
    contact: dict[str, Any]


def read_eval_contacts(eval_dirs: list[Path]) -> tuple[list[PickedContact], dict[Path, int]]:
    """Every first contact of the evaluations' runs, and each evaluation's SUMO seed."""
    out: list[PickedContact] = []
    seeds: dict[Path, int] = {}
    for d in eval_dirs:
        config = d / "config.json"
        if not config.is_file() or not (d / "runs").is_dir():
            raise UserError(f"{d} is not a traffic-eval directory (no config.json and runs/)")
        seeds[d] = int(json.loads(config.read_text()).get("seed", 0))
        for summary in sorted((d / "runs").glob("*.json")):
            s = json.loads(summary.read_text())
            if s.get("contacts") is None:
                raise UserError(f"{summary} records no contacts (an evaluation older than the truth rule): "
                                f"run traffic-eval again into a new --out")
            out += [PickedContact(d, summary.stem, c) for c in first_contacts(s["contacts"])]
    return out, seeds


def pick(contacts: list[PickedContact], *, per_kind: int, seed: int) -> dict[str, list[PickedContact]]:
    """Up to ``per_kind`` contacts of each kind, seeded; a contact both vehicles saw first is drawn once
    (from the side listed first)."""
    rng = random.Random(seed)
    picked: dict[str, list[PickedContact]] = {}
    seen: set[tuple[Any, ...]] = set()
    distinct = []
    for c in contacts:
        key = (str(c.eval_dir), c.net, frozenset((str(c.contact["vehicle_id"]), str(c.contact["other_id"]))),
               round(float(c.contact["time_s"]), 1))
        if key not in seen:
            seen.add(key)
            distinct.append(c)
    for kind in KINDS:
        of = [c for c in distinct if c.contact["kind"] == kind]
        if of:
            picked[kind] = sorted(rng.sample(of, min(per_kind, len(of))),
                                  key=lambda c: (str(c.eval_dir), c.net, c.contact["time_s"]))
    return picked


def _replay(eval_dir: Path, net: str, seed: int, times: list[float]) -> dict[float, list[Any]]:
    """Every vehicle's state at each of ``times`` in a headless replay of the net's run."""
    from risk_plugin.plugin.run import SSM_ARGS
    from risk_plugin.sim.session import SessionConfig, SumoSession, snapshot

    sumocfg = eval_dir / "nets" / net / "scenario.sumocfg"
    if not sumocfg.is_file():
        raise UserError(f"{sumocfg} not found: the evaluation's nets are needed to replay its contacts")
    import tempfile

    out: dict[float, list[Any]] = {}
    with tempfile.TemporaryDirectory(prefix="risk-plugin-contacts-") as tmp:
        cfg = SessionConfig(sumocfg=str(sumocfg), step_length_s=0.05, seed=seed,
                            extra_args=(*SSM_ARGS, "--device.ssm.file", str(Path(tmp) / "ssm.xml")))
        with SumoSession(cfg) as session:
            sim = session.sim
            for t in sorted(times):
                while float(sim.simulation.getTime()) < t - 1e-6:
                    if sim.simulation.getMinExpectedNumber() == 0:
                        break
                    sim.simulationStep()
                out[t] = snapshot(sim)
    return out


def _tile(ax: Any, lanes: list[Any], states: list[Any], c: dict[str, Any]) -> bool:
    """Draw one contact; False when the replay does not have both vehicles (the tile says so)."""
    from matplotlib.patches import Polygon

    by_id = {s.vehicle_id: s for s in states}
    me, them = by_id.get(str(c["vehicle_id"])), by_id.get(str(c["other_id"]))
    if me is None or them is None:
        ax.set_title(f"{c['kind']}: replay mismatch (vehicle not in the net at {c['time_s']:.2f} s)", fontsize=7)
        ax.axis("off")
        return False
    cx = 0.5 * (me.centre_xy[0] + them.centre_xy[0])
    cy = 0.5 * (me.centre_xy[1] + them.centre_xy[1])
    for shape, width in lanes:
        xs, ys = zip(*shape, strict=True)
        ax.plot(xs, ys, color="0.55", linewidth=width * 72 / (2 * VIEW_HALF_M) * 2.2, solid_capstyle="butt", zorder=1)
    for s in states:
        if abs(s.centre_xy[0] - cx) > 2 * VIEW_HALF_M or abs(s.centre_xy[1] - cy) > 2 * VIEW_HALF_M:
            continue
        col = "tab:red" if s is me else ("tab:blue" if s is them else "0.9")
        x0, y0 = s.centre_xy
        co, si = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        hl, hw = s.length_m / 2, s.width_m / 2
        corners = [(x0 + dx * co - dy * si, y0 + dx * si + dy * co) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
        ax.add_patch(Polygon(corners, closed=True, facecolor=col, edgecolor="k", linewidth=0.4, zorder=3))
        if s is me or s is them:
            ax.arrow(x0, y0, s.speed_mps * co * 0.5, s.speed_mps * si * 0.5, width=0.12, color="k", zorder=4)
    ax.set_xlim(cx - VIEW_HALF_M, cx + VIEW_HALF_M)
    ax.set_ylim(cy - VIEW_HALF_M, cy + VIEW_HALF_M)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_facecolor((0.42, 0.6, 0.38))
    seen = "SUMO reported" if c["sumo_reported"] else "boxes only"
    counted = "a collision" if c["counts"] else "not a collision"
    ax.set_title(f"{c['kind']} ({counted}, {seen})\n{c['vclass']} {c['speed_mps']:.1f} m/s (red) – "
                 f"{c['other_vclass']} {c['other_speed_mps']:.1f} m/s (blue)\nrelative {c['relative_speed_mps']:.1f} m/s, "
                 f"{c['angle_deg']:.0f}°, overlap {c['overlap_depth_m']:.2f} m", fontsize=6.5)
    return True


def contact_sheets(eval_dirs: list[str | Path], *, out: str | Path, per_kind: int = 4, seed: int = 0,
                   log: Any = None) -> dict[str, Any]:
    """See the module docstring; returns the kinds table and the sheets written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib

    if per_kind < 1:
        raise UserError(f"--per-kind must be >= 1, got {per_kind}")
    say = log or (lambda m: None)
    dirs = [Path(d) for d in eval_dirs]
    out = check_output_dir(out, what="--out")
    contacts, seeds = read_eval_contacts(dirs)
    out.mkdir(parents=True, exist_ok=True)
    table = contact_kinds_table([{**c.contact, "vehicle_id": f"{c.eval_dir.name}/{c.net}/{c.contact['vehicle_id']}"}
                                 for c in contacts])
    picked = pick(contacts, per_kind=per_kind, seed=seed)
    wanted: dict[tuple[Path, str], list[float]] = {}
    for cs in picked.values():
        for c in cs:
            wanted.setdefault((c.eval_dir, c.net), []).append(float(c.contact["time_s"]))
    scenes: dict[tuple[Path, str], dict[float, list[Any]]] = {}
    lanes: dict[tuple[Path, str], list[Any]] = {}
    for (d, net), times in sorted(wanted.items()):
        say(f"contacts: replaying {d.name}/{net} to {len(times)} contact(s)")
        scenes[(d, net)] = _replay(d, net, seeds[d], times)
        n = sumolib.net.readNet(str(d / "nets" / net / "net.net.xml"), withInternal=True)
        lanes[(d, net)] = [(lane.getShape(), lane.getWidth()) for e in n.getEdges(withInternal=True) for lane in e.getLanes()]
    sheets, mismatches = [], 0
    for kind, cs in picked.items():
        fig, axes = plt.subplots(1, len(cs), figsize=(2.6 * len(cs), 3.0), squeeze=False)
        for ax, c in zip(axes[0], cs, strict=True):
            key = (c.eval_dir, c.net)
            mismatches += not _tile(ax, lanes[key], scenes[key][float(c.contact["time_s"])], c.contact)
        fig.tight_layout()
        path = out / f"contacts_{kind}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        sheets.append(str(path))
    md = (f"# Contacts of {', '.join(d.name for d in dirs)}\n\nEach vehicle's first contact, by kind "
          f"(sim/contacts.py; the truth rule counts every kind but touch and cyclists_merging):\n\n"
          + contact_kinds_markdown(table) + "\n"
          + "\n".join(f"![{Path(p).stem}]({Path(p).name})" for p in sheets) + "\n")
    atomic_write_text(out / "contacts.md", md)
    return {"kinds": table, "sheets": sheets, "contacts": len(contacts),
            "drawn": sum(len(cs) for cs in picked.values()), "replay_mismatches": mismatches}
