# The published sensor track (results/sensor/): every built-in method at depth noise {0, 0.5, 1}
# x mask noise {0, 0.5}, 10 instances per decile, with picks. Each scene is generated once and
# evaluated in all six sensor cells, so the differences between cells are paired.
methods: [waldo, sam6d, vit-ransac, fpfh-icp]
deciles: all
per_decile: 10
seed: 2026
pick: true
rerun: false
distractors: [3]
depth_noise: [0, 0.5, 1]
mask_noise: [0, 0.5]
workers: 2
