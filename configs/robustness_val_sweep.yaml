# Sensor robustness on the validation objects (issue 31, item 1): a selection input, not a
# published test result. waldo beside fpfh-icp and waldo's two halves (waldo-nonet: the prior's
# runs ranked by waldo's score, no network; waldo-noprior: the network's own hypotheses, ranked,
# the prior withheld). Each scene is generated once and evaluated in every sensor cell (depth
# noise x mask source, mask noise on gt masks only), so the losses are paired on the same scenes.
# Run it for seeds 2026 and 2027 (150 scenes each): results/robustness_val.md.
split: val
methods: [waldo, fpfh-icp, waldo-nonet, waldo-noprior]
deciles: all
per_decile: 15
distractors: [3]
depth_noise: [0, 0.5]
mask_noise: [0, 0.5]
masks: [gt, detector]
pick: false
rerun: false
workers: 2
