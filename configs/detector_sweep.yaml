# The published detector track (results/detector/): every built-in method on ground-truth masks
# and on rgbd-templates detections of the same scenes (paired), 3 instances per decile, no picks.
methods: [waldo, sam6d, vit-ransac, fpfh-icp]
deciles: all
per_decile: 3
seed: 2026
pick: false
rerun: false
distractors: [3]
masks: [gt, detector]
workers: 2
