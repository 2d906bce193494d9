"""``make demo``: the built-in intersection sweep with the paper model, and what a person looks at.

The sweep runs the paper's four two-car scenarios, the laboratory the paper model (``--model
paper``) was made for; ``--model traffic`` (the default elsewhere) or any model directory runs it
with another model.

Writes into OUT: ``sweep/`` (runs.jsonl, per-run risk logs, summary.md), ``risk_over_time.png``
(DPM risk with its 5–95 % band beside SUMO's TTC warning, for a colliding and a missing episode),
``birdseye.mp4`` (the intersection from above, the ego's three camera images and a risk bar — the
paper's figure 3, animated) and ``demo_summary.md``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.judge.sweep_tables import markdown, summary_table
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.risklog import read_log
from risk_plugin.plugin.sweep import SweepConfig, sweep

DEMO_DELAYS = (0.5, 1.5)


def risk_over_time(logs: dict[str, Path], out: Path, *, threshold: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(logs), 1, figsize=(8, 3 * len(logs)), sharex=False, squeeze=False)
    for ax, (title, path) in zip(axes[:, 0], logs.items(), strict=True):
        rows = read_log(path).to_pylist()
        dpm = [r for r in rows if r["method"] == "dpm" and r["vehicle_id"] == "ego"]
        ttc = [r for r in rows if r["method"] == "ttc" and r["vehicle_id"] == "ego"]
        t = np.array([r["time_s"] for r in dpm])
        ax.fill_between(t, [r["p_q05"] for r in dpm], [r["p_q95"] for r in dpm], alpha=0.3, label="DPM 5–95 %")
        ax.plot(t, [r["p_mean"] for r in dpm], label="DPM p_mean")
        ax.plot([r["time_s"] for r in ttc], [r["p_mean"] for r in ttc], "--", label="TTC score (SSM)")
        ax.axhline(threshold, color="grey", lw=0.8, ls=":")
        coll = [r["time_s"] + r["time_to_collision_s"] for r in dpm
                if r["time_to_collision_s"] is not None and not math.isnan(r["time_to_collision_s"])]
        if coll:
            ax.axvline(coll[0], color="red", lw=1.2, label="collision")
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("P(collision)")
        ax.set_title(title)
        ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("simulation time (s)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


class BirdsEye:
    """Collects frames from the plugin's frame hook and writes the MP4."""

    def __init__(self, net_file: Path, *, ego: str = "ego", scale_px_per_m: float = 4.0, half_m: float = 45.0):
        import sumolib

        self.net = sumolib.net.readNet(str(net_file), withInternal=True)
        self.ego = ego
        self.s = scale_px_per_m
        self.half = half_m
        self.frames: list[np.ndarray] = []
        self._last_risk: Any = None
        cx, cy = self.net.getNode("C").getCoord() if self.net.hasNode("C") else (0.0, 0.0)
        self.centre = (cx, cy)
        self.base = self._draw_roads()

    def _px(self, x: float, y: float) -> tuple[int, int]:
        size = int(2 * self.half * self.s)
        return (int((x - self.centre[0] + self.half) * self.s), int(size - (y - self.centre[1] + self.half) * self.s))

    def _draw_roads(self) -> np.ndarray:
        import cv2

        size = int(2 * self.half * self.s)
        img = np.full((size, size, 3), (70, 125, 60), dtype=np.uint8)
        for edge in self.net.getEdges(withInternal=True):
            for lane in edge.getLanes():
                pts = np.array([self._px(x, y) for x, y in lane.getShape()], dtype=np.int32)
                cv2.polylines(img, [pts], False, (60, 60, 60), max(1, int(lane.getWidth() * self.s)))
        for node in self.net.getNodes():
            shape = node.getShape()
            if len(shape) >= 3:
                cv2.fillPoly(img, [np.array([self._px(x, y) for x, y in shape], dtype=np.int32)], (60, 60, 60))
        return img

    def __call__(self, now: float, states: list[Any], images: dict[str, dict[str, np.ndarray]],
                 verdicts: dict[str, Any]) -> None:
        import cv2

        if self.ego in verdicts:
            self._last_risk = verdicts[self.ego]
        top = self.base.copy()
        for s in states:
            cx, cy = s.centre_xy
            c, si = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
            hl, hw = s.length_m / 2, s.width_m / 2
            corners = [(cx + dx * c - dy * si, cy + dx * si + dy * c) for dx, dy in
                       ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
            pts = np.array([self._px(x, y) for x, y in corners], dtype=np.int32)
            colour = (240, 240, 240) if s.vehicle_id == self.ego else tuple(int(v) for v in s.color[:3])
            cv2.fillPoly(top, [pts], colour)
            if s.vehicle_id == self.ego:
                cv2.polylines(top, [pts], True, (0, 0, 0), 2)
        cams = images.get(self.ego)
        h = top.shape[0] // 3
        if cams:
            tiles = []
            for k in cams:
                tile = cv2.resize(cams[k], (h - 4, h - 4), interpolation=cv2.INTER_NEAREST)
                tile = cv2.copyMakeBorder(tile, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(0, 0, 0))
                cv2.putText(tile, k, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 160), 1, cv2.LINE_AA)
                tiles.append(tile)
            strip = np.concatenate(tiles, axis=1)
            strip = cv2.resize(strip, (top.shape[1], h), interpolation=cv2.INTER_NEAREST)
        else:
            strip = np.zeros((h, top.shape[1], 3), dtype=np.uint8)
        bar = np.full((top.shape[0] + h, 70, 3), 255, dtype=np.uint8)
        r = self._last_risk
        if r is not None:
            full = bar.shape[0] - 40
            y_mean = 20 + int((1 - r.p_mean) * full)
            colour = (int(255 * min(1, 2 * r.p_mean)), int(255 * min(1, 2 * (1 - r.p_mean))), 0)
            cv2.rectangle(bar, (15, y_mean), (55, 20 + full), colour, -1)
            y5, y95 = 20 + int((1 - r.p_q05) * full), 20 + int((1 - r.p_q95) * full)
            cv2.line(bar, (35, y5), (35, y95), (0, 0, 0), 2)
            cv2.putText(bar, f"{r.p_mean:.2f}", (8, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
            cv2.putText(bar, r.mode, (2, bar.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
        frame = np.concatenate([np.concatenate([top, strip], axis=0), bar], axis=1)
        cv2.putText(frame, f"t={now:5.2f}s", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1)
        self.frames.append(frame)

    def write(self, path: Path, *, fps: float = 20.0) -> Path:
        import cv2

        if not self.frames:
            raise RuntimeError("no frames were recorded")
        h, w = self.frames[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        try:
            for f in self.frames:
                writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        return path


def run_demo(*, out: str | Path, seed: int = 0, workers: int = 2, samples: int = 100,
             model: str | None = "paper", progress: bool = True,
             delays_s: tuple[float, ...] = DEMO_DELAYS) -> dict[str, Any]:
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.scenarios import default_net_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plugin = PluginConfig(samples=samples, seed=seed)
    cfg = SweepConfig(delays_s=delays_s, seeds=(seed,), model=model, plugin=plugin)
    rows = sweep(cfg, out=out / "sweep", workers=workers, progress=progress)
    table = summary_table(rows)
    md = markdown(table)
    (out / "sweep" / "summary.md").write_text(md + "\n")
    # the risk over time of one colliding and one missing episode (no reaction)
    pick = {}
    for r in rows:
        if r["variant"] != "none":
            continue
        if r["scenario"] == "from_right" and r["collided"] and "collision" not in pick:
            pick["collision"] = r
        if r["scenario"] == "headon_miss" and "miss" not in pick:
            pick["miss"] = r
    logs = {f"{r['scenario']} delay {r['delay_s']} s ({'collides' if r['collided'] else 'no collision'})":
            Path(r["log"]) for r in pick.values()}
    plot = risk_over_time(logs, out / "risk_over_time.png", threshold=cfg.plugin.flag_threshold)  # resolved for the model
    # the birds-eye video of the colliding episode
    video_row = pick.get("collision") or rows[0]
    eye = BirdsEye(default_net_file())
    run(RunConfig(scenario=video_row["scenario"], delay_s=video_row["delay_s"], seed=video_row["seed"],
                  model=model, plugin=plugin, log=str(out / "birdseye_risk.parquet")), on_frame=eye)
    video = eye.write(out / "birdseye.mp4")
    summary = {"summary_table": str(out / "sweep" / "summary.md"), "risk_logs": str(out / "sweep" / "logs"),
               "risk_over_time": str(plot), "birdseye_video": str(video),
               "birdseye_risk_log": str(out / "birdseye_risk.parquet"), "runs": len(rows)}
    (out / "demo_summary.md").write_text("# risk-plugin demo\n\n" + md + "\n\n" +
                                         "\n".join(f"- {k}: `{v}`" for k, v in summary.items()) + "\n")
    (out / "demo_summary.json").write_text(json.dumps({"table": table, **summary}, indent=2))
    return {"table": table, "markdown": md, **summary}
