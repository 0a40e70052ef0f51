"""The overlay picture of a registration: scan and fitted body, front and side."""

from __future__ import annotations

import numpy as np

# Views (yaw degrees, see gdna_cli.render): front and the body's left side.
OVERLAY_YAWS = (0.0, 90.0)
# Share of the body's normal-map colour over the greyed scan where the body is (the rest is
# the scan), so the silhouette of the body shows through the clothes.
BODY_ALPHA = 0.65
# The scan is drawn grey (luminance of its normal map) scaled to this brightness.
SCAN_GREY = 0.8
OVERLAY_SIZE = 512


def composite(scan_map: np.ndarray, body_map: np.ndarray) -> np.ndarray:
    """scan_map, body_map: (H, W, 3) uint8 normal maps with black backgrounds -> (H, W, 3) uint8.

    The scan in grey, the body in its normal colours blended over it.
    """
    scan = scan_map.astype(np.float32)
    grey = (scan.mean(-1, keepdims=True) * SCAN_GREY).repeat(3, -1)
    body = body_map.astype(np.float32)
    on_body = (body_map.max(-1, keepdims=True) > 0).astype(np.float32) * BODY_ALPHA
    out = grey * (1 - on_body) + body * on_body
    return np.clip(out, 0, 255).astype(np.uint8)


def overlay_image(scan_v: np.ndarray, scan_f: np.ndarray | None, body_v: np.ndarray, body_f: np.ndarray,
                  size: int = OVERLAY_SIZE, name: str = "body", alone: bool = False) -> np.ndarray:
    """Scan (V, 3)/(F, 3) and body (Vb, 3)/(Fb, 3), both in the normalised frame (Z up, facing -Y).

    Returns one (H, W, 3) uint8 sheet: scan front, overlay front, scan side, overlay side; with
    ``alone`` the body by itself after each scan panel too (scan, body, overlay per row). ``name``
    labels the body ("body", "fit"). A point cloud (faces None) is drawn as the body only over a
    blank scan panel.
    """
    from gdna_cli.render import contact_sheet, fit_frame, render_normal_map

    both = body_v if scan_f is None else np.concatenate([scan_v, body_v])
    frame = fit_frame(both, OVERLAY_YAWS)
    images, labels = [], []
    for yaw, view in zip(OVERLAY_YAWS, ("front", "side")):
        body_map = render_normal_map(body_v, body_f, yaw_deg=yaw, size=size, frame=frame)
        if scan_f is not None:
            scan_map = render_normal_map(scan_v, scan_f, yaw_deg=yaw, size=size, frame=frame)
        else:
            scan_map = np.zeros_like(body_map)
        images += [scan_map, body_map] if alone else [scan_map]
        labels += [f"scan, {view}", f"{name}, {view}"] if alone else [f"scan, {view}"]
        images.append(composite(scan_map, body_map))
        labels.append(f"{name} in scan, {view}")
    return contact_sheet(images, labels, columns=3 if alone else 4)
