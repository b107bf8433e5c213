"""How far a network sees the zoom-ins training showed it: for every left frame of a drive, the median over
each corner window of the rescaled disparity of its zoom-in over the image's own (``vdepth.zoomed_views.
window_scales``), then the median of those per window over the frames:

    python docs/zoom_scales.py --checkpoint runs/demo/train/last.pt runs/demo/train_member1/last.pt \\
        --data $VDEPTH_KITTI_ROOT --drive 2011_09_26_drive_0009_sync --frames 39-50

1 for a network that gives every view of a scene the same depth; ``1 / zoom`` for one blind to the zoom; the
top windows above 1 and the bottom ones below for one that reads depth from the image row (a window moves
the scene's rows). Prints one JSON line per window and one summary line. Images only, no ground truth.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from vdepth.data.kitti import find_drives, get_drive, left_path, load_image
from vdepth.data.splits import parse_frame_range
from vdepth.image import resize_image
from vdepth.inference import image_tensor, load_for_inference, net_device_dtype
from vdepth.zoomed_views import corner_windows, window_scales

WINDOW_NAMES = ("top left", "top right", "bottom left", "bottom right")


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", nargs="+", required=True, help="one network, or several as one")
    ap.add_argument("--data", required=True, help="KITTI raw root")
    ap.add_argument("--drive", required=True, help="a drive's name, e.g. 2011_09_26_drive_0009_sync")
    ap.add_argument("--frames", default=None, help="FIRST-LAST frame numbers (default: all)")
    ap.add_argument("--zoom", type=float, default=1.25, help="the zoom factor of the windows (> 1)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if not args.zoom > 1.0:
        raise SystemExit(f"zoom_scales: --zoom: expected a zoom factor > 1, got {args.zoom}")
    torch.set_num_threads(args.threads)
    drive = get_drive(find_drives(args.data), args.drive)
    span = parse_frame_range(args.frames)
    frames = [f for f in drive.frames if span is None or span[0] <= int(f) <= span[1]]
    if not frames:
        raise SystemExit(f"zoom_scales: {drive.name}: no frame numbered {args.frames}")
    net, _, height, width = load_for_inference(args.checkpoint, "cpu")
    net.eval()
    dev, dtype = net_device_dtype(net)
    scales = torch.cat([window_scales(net, image_tensor([resize_image(load_image(left_path(drive, f)), height, width)],
                                                        dev, dtype), args.zoom) for f in frames]).numpy()
    records = []
    for k, (y0, x0, h, w) in enumerate(corner_windows(height, width, args.zoom)):
        rec = {"window": WINDOW_NAMES[k], "y0": y0, "x0": x0, "h": h, "w": w,
               "median_scale": round(float(np.median(scales[:, k])), 4),
               "range": [round(float(scales[:, k].min()), 4), round(float(scales[:, k].max()), 4)]}
        records.append(rec)
        print(json.dumps(rec))
    top, bottom = np.median(scales[:, :2]), np.median(scales[:, 2:])
    print(f"{drive.name}, {len(frames)} frames, zoom {args.zoom:g}: window / own disparity, median {np.median(scales):.3f} "
          f"(1: every view the same depth; {1 / args.zoom:.3f}: blind to the zoom); top windows {top:.3f}, bottom "
          f"windows {bottom:.3f}")
    return records


if __name__ == "__main__":
    main()
