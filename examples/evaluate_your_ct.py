"""Evaluate fluorotwin on your own CT: a NIfTI CT + TotalSegmentator labels -> the paper's protocol.

Run TotalSegmentator on your CT (``TotalSegmentator -i ct.nii.gz -o labels.nii.gz --ml``), then:

    python examples/evaluate_your_ct.py --ct ct.nii.gz --labels labels.nii.gz --names total

`--names` is TotalSegmentator's id table ("total" for v2's `total` task, "total_v1" for v1's), a JSON/text
sidecar, or left out when the label file carries its table in the header or is a folder of
``<structure>.nii.gz`` masks.
The CT becomes a `Phantom` (RAS -> LPS handled), random C-arm views of it are simulated, an oracle
calibrated to the paper's per-prompt segmentation quality segments them, and the paper's protocol
(every view the current one, 2-5 views per subset) reports per prompt the 3D centroid error and the
box precision/recall for the paper's fusion rule and the twin's default, beside the paper's Table 2.

No CT at hand? ``--write-example-data DIR`` writes the synthetic torso as such a NIfTI pair first;
``--small`` keeps everything to seconds (what CI runs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fluorotwin.estimators import BEST, PAPER
from fluorotwin.evaluate import paper_protocol
from fluorotwin.phantom import Phantom, torso
from fluorotwin.phantom.nifti import save_nifti
from fluorotwin.viz import paper_table


def write_example_data(folder: Path, spacing_mm: float) -> tuple[Path, Path, Path]:
    """The synthetic torso as a CT (HU) and a multi-label map in NIfTI, with a JSON id -> name sidecar."""
    folder.mkdir(parents=True, exist_ok=True)
    phantom = torso(seed=1, spacing_mm=spacing_mm)
    ct = save_nifti(phantom.ct, phantom.grid.world_from_index, folder / "ct.nii.gz")
    labels = save_nifti(phantom.labels, phantom.grid.world_from_index, folder / "labels.nii.gz")
    names = folder / "labels.json"
    names.write_text(json.dumps({str(i): name for i, name in phantom.names.items()}, indent=1))
    return ct, labels, names


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ct", type=Path, help="NIfTI CT in HU")
    parser.add_argument("--labels", type=Path, help="multi-label NIfTI or a folder of per-structure masks")
    parser.add_argument("--names", help="'total' (v2), 'total_v1' (v1), a sidecar path, or nothing "
                        "(header / file names)")
    parser.add_argument("--write-example-data", type=Path, metavar="DIR",
                        help="write the synthetic torso as ct.nii.gz, labels.nii.gz, labels.json; use it")
    parser.add_argument("--prompts", nargs="+", help="default: the paper's prompts your labels contain")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    parser.add_argument("--small", action="store_true", help="few views and subsets (CI)")
    args = parser.parse_args(argv)
    if args.write_example_data is not None:
        spacing = 6.0 if args.small else 3.0
        args.ct, args.labels, args.names = write_example_data(args.write_example_data, spacing)
    if args.ct is None or args.labels is None:
        parser.error("give --ct and --labels (or --write-example-data DIR)")

    phantom = Phantom.from_nifti(args.ct, args.labels, args.names)
    print(f"loaded {phantom!r}")
    n_views, subsets, size = (6, 12, 48) if args.small else (46, 2000, 128)
    result = paper_protocol([phantom], args.prompts, n_views=n_views, total_subsets=subsets,
                            configs=(PAPER, BEST), logits_size=size, max_workers=args.workers,
                            progress=not args.small)
    paper = {k.lower(): v for k, v in paper_table("3d").items()}
    print(f"{result.n_subsets} view subsets; centroid error mm / box precision / box recall "
          "(the paper's Table 2)")
    for config in (PAPER, BEST):
        print(f"## {config.name}")
        for prompt, row in result.table(config).items():
            ref = paper.get(prompt.lower())
            ref_text = (f"   (paper {ref['centroid_error_mm_mean']:.1f} / {ref['bbox_precision_mean']:.2f} / "
                        f"{ref['bbox_recall_mean']:.2f})") if ref else ""
            print(f"  {prompt:28s} {row['centroid_error'][0]:6.1f} / {row['precision_box'][0]:.2f} / "
                  f"{row['recall_box'][0]:.2f}  n={row['n']}{ref_text}")
    return result.to_dict()


if __name__ == "__main__":
    main()
