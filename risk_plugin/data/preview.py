"""Human-viewable previews of an episode: a contact sheet PNG (frames × cameras) and an MP4."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from risk_plugin.data.episode_io import EpisodeRecord


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img)
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 0), 1, cv2.LINE_AA)
    return out


def _tile(record: EpisodeRecord, i: int, scale: int) -> np.ndarray:
    import cv2

    cams = record.cameras
    row = []
    for c in cams:
        img = record.images[c][i]
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        row.append(_label(img, c))
    strip = np.concatenate([np.pad(r, ((1, 1), (1, 1), (0, 0)), constant_values=255) for r in row], axis=1)
    return strip


def contact_sheet(record: EpisodeRecord, path: str | Path, *, n_frames: int = 8, scale: int = 2) -> Path:
    """Rows are frames evenly spaced from t=0 to the end (time to event in the label), columns cameras."""
    import cv2

    if not record.images:
        raise ValueError("episode has no images (rendered with --no-render)")
    idx = np.unique(np.linspace(0, record.n_frames - 1, n_frames).round().astype(int))
    rows = []
    for i in idx:
        strip = _tile(record, int(i), scale)
        head = np.full((16, strip.shape[1], 3), 255, dtype=np.uint8)
        text = f"t={record.time_s[i]:.2f}s  tte={record.time_to_event_s[i]:+.2f}s"
        cv2.putText(head, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([head, strip], axis=0))
    title = np.full((20, rows[0].shape[1], 3), 255, dtype=np.uint8)
    scen = record.meta.get("scenario", record.meta.get("source", ""))
    cv2.putText(title, f"{record.episode_id} {scen} collided={record.collided} event={record.event_time_s:.2f}s",
                (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.concatenate([title, *rows], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path


def episode_video(record: EpisodeRecord, path: str | Path, *, scale: int = 3) -> Path:
    """All frames, cameras side by side, at the recording rate (20 fps for 0.05 s steps)."""
    import cv2

    if not record.images:
        raise ValueError("episode has no images (rendered with --no-render)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    first = _tile(record, 0, scale)
    fps = 1.0 / record.step_length_s
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not writer.isOpened():
        raise RuntimeError(f"opencv cannot write MP4 to {path}")
    try:
        for i in range(record.n_frames):
            frame = _label(_tile(record, i, scale), f"t={record.time_s[i]:.2f}")
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
