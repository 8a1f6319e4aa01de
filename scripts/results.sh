#!/usr/bin/env bash
# Regenerates everything under results/ (one command): the fixed unseen-object evaluation dataset,
# the methods + ablations table, the method benchmark, the methods table (results/methods/), the
# standard occlusion sweep, the sensor, detector and paired sensor tracks and the clutter-removal protocol. Each step resumes if
# interrupted. Pass --quick to skip the (long) sweeps and the clutter removal.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE
wb=.venv/bin/waldo-bench
$wb scenes --out runs/eval_unseen --deciles all --count 30 --seed 2026
# the evaluation is also stored in the shipped weights' records (meta.evaluation)
$wb ablate --dataset runs/eval_unseen --methods waldo,sam6d,fpfh-icp --ablation-per-decile 5 --out results/ablation.json \
  --record waldo/weights/waldo.json --record waldo/weights/sam6d.json --record waldo/weights/waldo_noaug.json \
  --dataset-note "waldo-bench scenes --out runs/eval_unseen --deciles all --count 30 --seed 2026 (unseen test-split objects, ground-truth visible masks; 300 images, one occlusion target each)"
# every row of the methods table with its latency on an idle host, each method in its own process
$wb bench methods --methods waldo,sam6d,fpfh-icp,fpfh-icp+verify,waldo-nonet,waldo-noprior,vit-ransac,waldo-icp \
  --dataset runs/eval_unseen --per-decile 10 --md results/bench.md
# the methods table: what waldo's network earns (waldo without its network, without its prior, the
# classical baseline with and without waldo's verification), 2 seeds x 300 occlusion targets, paired
for seed in 2026 2027; do
  $wb sweep --config configs/methods_sweep.yaml --seed $seed --out runs/methods_s$seed
done
$wb compare --runs runs/methods_s2026 runs/methods_s2027 --methods fpfh-icp,fpfh-icp+verify,waldo-nonet,waldo-noprior,waldo,sam6d \
  --reference waldo --out results/methods
# grasp planners on the same scenes: pose-based (waldo's estimate) against model-free (antipodal)
$wb sweep --config configs/planners_sweep.yaml --out runs/planners_pose
$wb sweep --config configs/planners_sweep.yaml --grasp-planner antipodal --out runs/planners_antipodal
$wb compare --picks --runs runs/planners_pose runs/planners_antipodal --out results/planners
if [ "${1:-}" != "--quick" ]; then
  $wb sweep --config configs/standard_sweep.yaml --out runs/standard
  mkdir -p results/sweep
  cp runs/standard/{summary.json,results.md,recall_per_decile.png,pick_per_decile.png,ar_vs_uar.png,sweep_config.json} results/sweep/
  # the sensor track: every method at depth noise {0, 0.5, 1} x mask noise {0, 0.5}, paired scenes
  $wb sweep --config configs/sensor_sweep.yaml --out runs/sensor
  mkdir -p results/sensor
  cp runs/sensor/{summary.json,results.md,sweep_config.json,recall_per_decile.png,pick_per_decile.png,ar_vs_uar.png} results/sensor/
  cp runs/sensor/{uar_by_depth_noise.png,uar_by_mask_noise.png,heatmap_depth_noise.png,heatmap_mask_noise.png} results/sensor/
  # the detector track: every method on ground-truth masks and on rgbd-templates detections, paired
  $wb sweep --config configs/detector_sweep.yaml --out runs/detector
  mkdir -p results/detector
  cp runs/detector/{summary.json,results.md,sweep_config.json,recall_per_decile.png,ar_vs_uar.png,uar_by_masks.png,heatmap_masks.png} results/detector/
  # the paired sensor track: what depth noise, mask noise and detector masks cost waldo and fpfh-icp
  # on the same 300 scenes (two seeds), the reference's loss against the baseline's
  for seed in 2026 2027; do
    $wb sweep --config configs/sensor_paired_sweep.yaml --seed $seed --out runs/sensor_paired_s$seed
  done
  $wb compare --losses --runs runs/sensor_paired_s2026 runs/sensor_paired_s2027 --methods waldo,fpfh-icp \
    --reference waldo --out results/sensor_paired \
    --note "Test split (the 12 unseen objects), configs/sensor_paired_sweep.yaml for seeds 2026 and 2027: 15 occlusion targets per decile each, 3 distractors, the shipped weights; detector masks are the best rgbd-templates detection of the target's object, a miss (correctness 0) when there is none."
  cp runs/sensor_paired_s2026/sweep_config.json results/sensor_paired/sweep_config.json
  # clutter removal (VGN/GIGA protocol): packed and pile, the oracle and the model-free planner on
  # the floating gripper, the oracle on the UR5e; 100 episodes of 5 objects each
  for layout in packed pile; do
    for run in oracle:floating antipodal:floating oracle:ur5e; do
      planner=${run%%:*} robot=${run##*:}
      name=$layout-$planner$([ "$robot" = ur5e ] && echo -ur5e)
      $wb declutter --planner "$planner" --layout "$layout" --robot "$robot" --objects-per-scene 5 --episodes 100 \
        --seed 0 --out "runs/declutter/$name"
      mkdir -p "results/declutter/$name"
      cp "runs/declutter/$name"/{declutter.json,declutter.md,declutter_config.json} "results/declutter/$name/"
    done
  done
fi
