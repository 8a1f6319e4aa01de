# The paired sensor track of the test split (results/sensor_paired/): what depth noise 0.5, mask
# noise 0.5 and detector masks each cost waldo and fpfh-icp on the same scenes. Each scene is
# generated once and evaluated in every sensor cell (depth noise x mask source, mask noise on gt
# masks only), so the losses are paired. Run for seeds 2026 and 2027 (150 scenes each), then
# `waldo-bench compare --losses` (scripts/results.sh). The validation counterpart, with waldo's two
# halves, is configs/robustness_val_sweep.yaml.
methods: [waldo, fpfh-icp]
deciles: all
per_decile: 15
distractors: [3]
depth_noise: [0, 0.5]
mask_noise: [0, 0.5]
masks: [gt, detector]
pick: false
rerun: false
workers: 2
