# The methods table (results/methods/): what waldo's network earns. waldo beside itself without
# the network (waldo-nonet: the registration prior's 5 runs ranked by waldo's score) and without
# the prior (waldo-noprior), the classical baseline with and without waldo's verification
# (fpfh-icp, fpfh-icp+verify: 9 RANSAC+ICP runs re-ranked by the same score) and sam6d.
# scripts/results.sh runs it for seeds 2026 and 2027 (2 x 300 occlusion targets) and compares the
# two folders with `waldo-bench compare`. Nothing is tuned on it.
methods: [fpfh-icp, fpfh-icp+verify, waldo-nonet, waldo-noprior, waldo, sam6d]
deciles: all
per_decile: 30
seed: 2026
pick: false
rerun: false
masks: gt
distractors: 3
workers: 2
