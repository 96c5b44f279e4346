"""Make a synthetic lesion mesh (STL, mm) for `rcmsnake reach` / `rcmsnake sweep`.

    python examples/make_lesion.py --out my_lesion.stl   # the example's shape (lesion_lobed.stl)
    python examples/make_lesion.py --shape multilobe --centre-mm 0 5 58 --volume-ml 6 --seed 3 \\
        --out /tmp/lesion.stl

``--out`` is required, so a run never replaces the shipped example by accident (regenerate
it on purpose with ``--out examples/lesion_lobed.stl``).

The example lesion is a lobed blob of 10 mL centred 50 mm behind hole 0 (hole frame), so part
of it lies in the dead zone right behind the cup: with the default insertion window the tip
reaches nothing closer than 45 mm to the RCM. Shapes: lobed, ellipsoid, multilobe, tilted
(rcmsnake.planning.phantoms). Needs the [mesh] extra (trimesh).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rcmsnake.fileio import atomic_file
from rcmsnake.planning.phantoms import SHAPES, lesion_mesh

EXAMPLE = Path(__file__).with_name("lesion_lobed.stl")


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", choices=SHAPES, default="lobed")
    parser.add_argument("--centre-mm", type=float, nargs=3, default=[4.0, -3.0, 50.0],
                        metavar=("X", "Y", "Z"),
                        help="centre in hole 0's frame [mm] (default: 4 -3 50)")
    parser.add_argument("--volume-ml", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tilt-deg", type=float, default=0.0)
    parser.add_argument("--out", type=Path, required=True,
                        help=f"STL file to write (the shipped {EXAMPLE.name} is the defaults' shape)")
    args = parser.parse_args(argv)
    mesh = lesion_mesh(args.shape, centre_mm=args.centre_mm, volume_ml=args.volume_ml, seed=args.seed,
                       tilt_deg=args.tilt_deg)
    with atomic_file(args.out, what="lesion mesh", binary=True) as fh:
        fh.write(mesh.export(file_type="stl"))
    print(f"{args.out}: {args.shape}, {mesh.volume / 1e3:.2f} mL, {len(mesh.faces)} triangles")
    return args.out


if __name__ == "__main__":
    main()
