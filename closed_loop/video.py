"""The closed loop's video: the front camera with the chosen corridor (green) and the candidate
corridors (orange) drawn in, beside highway-env's top-down view (`env.render()`, rgb_array), with a
few lines of text (planner, command, time, speed, status, latency, fallback). Written with OpenCV's
mp4v codec at the policy rate, into a temporary file beside the target that `close()` renames onto
it (a killed run leaves no half-written video under the asked name). Contours are in normalized
image coordinates (DESIGN.md)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["VideoWriter"]


# ----------------------------------------------------------------------------------------------
class VideoWriter:
    """Front camera (chosen corridor green, candidates orange) beside highway-env's top-down view."""

    CAM_SCALE = 2
    SIDE = 384

    def __init__(self, path: str | Path, fps: float):
        import cv2

        self.cv2 = cv2
        self.path = str(path)
        p = Path(self.path)
        self.tmp_path = str(p.with_name(f".{p.stem}.{os.getpid()}.partial{p.suffix or '.mp4'}"))
        self.fps = fps
        self.writer = None

    def _text(self, img, lines, x, y):
        for i, t in enumerate(lines):
            p = (x, y + 16 * i)
            self.cv2.putText(img, t, p, self.cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, self.cv2.LINE_AA)
            self.cv2.putText(img, t, p, self.cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, self.cv2.LINE_AA)

    def add(self, frame, info: dict | None, topdown: np.ndarray | None, lines: list[str]) -> None:
        cv2 = self.cv2
        from perception.contour import to_pixels
        from perception.viz import overlay

        s = self.CAM_SCALE
        if frame is not None:
            cands = [c for c in (info or {}).get("candidates_image", []) if c is not None]
            cam = overlay(frame.image, contours=cands, scale=s, colours=((255, 150, 40),))
            chosen = (info or {}).get("corridor_image")
            if chosen is not None and np.isfinite(chosen).all():
                H, W = frame.image.shape[:2]
                px = (to_pixels(np.asarray(chosen), H, W) + 0.5) * s - 0.5
                cv2.polylines(cam, [np.rint(px * 4).astype(np.int32)], True, (40, 255, 40), 2, cv2.LINE_AA, shift=2)
        else:
            cam = np.zeros((96 * s, 384 * s, 3), np.uint8)
            self._text(cam, ["no frame"], 10, 40)
        ch, cw = cam.shape[:2]
        side = self.SIDE
        canvas = np.full((max(side, ch + 16 * len(lines) + 12), cw + side, 3), 30, np.uint8)
        canvas[:ch, :cw] = cam
        if topdown is not None:
            th, tw = topdown.shape[:2]
            k = min(side / th, side / tw)
            td = cv2.resize(topdown, (max(1, int(tw * k)), max(1, int(th * k))), interpolation=cv2.INTER_AREA)
            y0 = (side - td.shape[0]) // 2
            canvas[y0:y0 + td.shape[0], cw:cw + td.shape[1]] = td
        self._text(canvas, lines, 8, ch + 18)
        if self.writer is None:
            h, w = canvas.shape[:2]
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(self.tmp_path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self.writer.isOpened():
                raise RuntimeError(f"cannot open a video writer for {self.path}")
            self.size = (w, h)
        if canvas.shape[1::-1] != self.size:
            canvas = cv2.resize(canvas, self.size)
        self.writer.write(cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        """Finish the file and move it onto the asked path."""
        if self.writer is not None:
            self.writer.release()
            self.writer = None
            os.replace(self.tmp_path, self.path)
