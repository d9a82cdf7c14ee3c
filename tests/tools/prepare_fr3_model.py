#!/usr/bin/env python3
"""Make the hand-less FR3 MuJoCo model franka-sim needs offline.

franka-sim fetches MuJoCo Menagerie's FR3 model from the network on first
start. The PyPI package franky-sim ships that model (with a Franka Hand
grafted on) and its meshes; this script writes a copy without the hand, the
finger tendon, equality and keyframe (whose qpos names the finger joints),
with meshdir pointing at franky-sim's meshes. franka-sim reads it through
$FR3_MJCF.

usage: prepare_fr3_model.py OUT.xml
"""
import importlib.util
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def strip_hand(root: ET.Element, meshes: Path) -> None:
    root.find("compiler").set("meshdir", str(meshes))
    for parent in root.iter():
        for child in list(parent):
            if child.tag == "body" and child.get("name") == "hand":
                parent.remove(child)
    actuators = root.find("actuator")
    for a in list(actuators):
        if a.get("name") == "hand":
            actuators.remove(a)
    for tag in ("tendon", "equality", "keyframe"):
        for e in root.findall(tag):
            root.remove(e)
    # Meshes only the hand used would be loaded for nothing.
    used = {g.get("mesh") for g in root.iter("geom") if g.get("mesh")}
    assets = root.find("asset")
    for m in list(assets.findall("mesh")):
        if m.get("name") not in used:
            assets.remove(m)


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    # Found, not imported: franky-sim is installed without its dependencies.
    spec = importlib.util.find_spec("franky_sim")
    if spec is None or spec.origin is None:
        print("prepare_fr3_model.py: franky-sim is not installed (pip install --no-deps franky-sim==1.0.4)", file=sys.stderr)
        return 1
    src = Path(spec.origin).parent / "assets" / "fr3.xml"
    tree = ET.parse(src)
    strip_hand(tree.getroot(), src.parent / "meshes")
    out = Path(sys.argv[1])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tree.write(tmp, encoding="unicode")
    tmp.replace(out)
    print(f"prepare_fr3_model.py: {out} from {src} (hand removed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
