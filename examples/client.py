"""A cell controller's client of `detr-pose serve`: the pick list of one image, then, with depth, the
6DoF poses. Needs the `requests` package.

    python examples/client.py http://127.0.0.1:8080 bin.png [depth.png camera.json] [--token-file F]
"""
import argparse
import pathlib
import sys

import requests


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url")
    parser.add_argument("image", type=pathlib.Path)
    parser.add_argument("depth", type=pathlib.Path, nargs="?")
    parser.add_argument("camera", type=pathlib.Path, nargs="?")
    parser.add_argument("--token-file", type=pathlib.Path)
    args = parser.parse_args()
    headers = {}
    if args.token_file:
        headers["Authorization"] = "Bearer " + args.token_file.read_text().strip()
    if args.depth and args.camera:
        files = {name: path.read_bytes() for name, path in
                 [("image", args.image), ("depth", args.depth), ("camera", args.camera)]}
        answer = requests.post(f"{args.url}/v1/pose", files=files, headers=headers, timeout=60)
    else:
        answer = requests.post(f"{args.url}/v1/detect", data=args.image.read_bytes(), timeout=60,
                               headers={**headers, "Content-Type": "image/png"})
    if answer.status_code != 200:
        error = answer.json()
        print(f"{answer.status_code} {error['error']}: {error['detail']}", file=sys.stderr)
        return 1
    result = answer.json()
    for rank, obj in enumerate(result.get("detections") or result["objects"]):
        x, y, w, h = obj["bbox_xywh_px"]
        pose = obj.get("fit") or {}
        t = pose.get("camera_from_object", {}).get("t")  # metres; "R" is the rotation, row-major
        where = f" t={[round(v, 4) for v in t]} m" if t else (f" {obj['status']}" if "status" in obj else "")
        print(f"{rank} {obj['category']} score {obj['score']:.2f} centre ({x + w / 2:.1f}, {y + h / 2:.1f}) px "
              f"angle {obj['angle_deg']:.1f} deg visibility {obj['visibility']:.2f}{where}")
    print(f"{result['schema']}: {result['timings_ms']['total']:.0f} ms", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
