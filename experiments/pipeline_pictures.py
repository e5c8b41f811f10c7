"""The README pictures of "NeRF in, boxes out, in one graph": saliency and scene editing on a
NeRF fitted to a generated room.

    nerfrpn data synth --out runs/graphroom --num-scenes 1 --seed 555 --max-res 64 --images
    nerfrpn nerf fit --data runs/graphroom/nerf/synth_00000 --out runs/graphroom_run --steps 700
    python experiments/pipeline_pictures.py --nerf-run runs/graphroom_run \
        --features runs/graphroom/features/synth_00000.npz --work runs/graphroom_pictures

Detects with the shipped model through the one-graph function, writes the density saliency
of the top 3 proposals, removes the proposal that best matches the room's largest labelled
object (`nerfrpn_jax.pipeline.edit`, margin 0.05 m), detects again on the edited run folder,
and writes docs/pipeline_saliency.png, docs/pipeline_edit.png and
experiments/results/pipeline_pictures.json (what was removed, IoUs before / after, timings).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.detect import inference, sources
from nerfrpn_jax.detect.proposals import save_proposals
from nerfrpn_jax.pipeline import edit, graph, saliency

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nerf-run", required=True)
    parser.add_argument("--features", required=True, help="the room's oracle features .npz (grid and labels)")
    parser.add_argument("--work", required=True, help="folder for proposals, saliency arrays and the edited run")
    parser.add_argument("--margin", type=float, default=edit.DEFAULT_MARGIN)
    args = parser.parse_args()
    work = Path(args.work)

    model = inference.load_model()
    method = inference.ModelMethod(model)
    field = sources.field_from_run(args.nerf_run, bbox_from=args.features)
    item, props = method.detect_field(field)
    save_proposals(work / "detect", props, name=field.name)
    gt = field.gt_boxes
    iou = np.asarray(rotated_iou_3d(props.boxes[:300], gt))
    target = int(np.argmax(np.prod(gt[:, 3:6], axis=1)))
    chosen = int(np.argmax(iou[:, target]))

    plan = graph.make_plan(field.field_config, field.frame, field.directions, trained_max_res=model.trained_max_res,
                           pad_multiple=max(model.detector.strides), delta=field.delta)
    sal = saliency.density_saliency(field.params, model.variables, model.detector, plan, top=3)
    sal_paths = saliency.write_saliency(work / "saliency", sal, title=f"{field.name}: shipped model on a fitted NeRF")
    files.write_bytes(ROOT / "docs" / "pipeline_saliency.png", Path(sal_paths["png"]).read_bytes())

    source = edit.source_from_run(args.nerf_run)
    frames = json.loads(Path(source.cameras["data_dir"], "transforms.json").read_text())["frames"]
    names = source.cameras["all"]["names"]
    closeups = [names.index(f["file_path"]) for f in frames if f.get("object_index") == target]
    views = (closeups[:2] + [0])[:3]
    result = edit.edit_field(source, props.boxes_world()[[chosen]], work / "edited", margin=args.margin,
                             views=views, removed_ids=[chosen])
    files.write_bytes(ROOT / "docs" / "pipeline_edit.png", (work / "edited" / edit.PICTURE_FILE).read_bytes())

    _, after = method.detect_field(sources.field_from_run(work / "edited", bbox_from=args.features))
    iou_after = np.asarray(rotated_iou_3d(after.boxes[:300], gt))
    top = 20
    record = {
        "nerf_run": args.nerf_run, "features": args.features, "target_object": target,
        "target_box_voxel": gt[target].tolist(), "removed_proposal": chosen,
        "removed_proposal_iou": float(iou[chosen, target]), "removed_proposal_score": float(props.scores[chosen]),
        "margin_m": args.margin, "rendered_views": result.record["rendered_views"],
        f"best_iou_with_target_top{top}_before": float(iou[:top, target].max()),
        f"best_iou_with_target_top{top}_after": float(iou_after[:top, target].max()),
        f"recall_25_other_objects_top{top}_before": float(np.mean(np.delete(iou[:top].max(0), target) >= 0.25)),
        f"recall_25_other_objects_top{top}_after": float(np.mean(np.delete(iou_after[:top].max(0), target) >= 0.25)),
        "timings_s": props.timings, "saliency_top_scores": sal["scores"][sal["valid"]].tolist(),
    }
    files.write_json(ROOT / "experiments" / "results" / "pipeline_pictures.json", record)
    for key, value in record.items():
        print(f"{key:45s} {value}")


if __name__ == "__main__":
    main()
