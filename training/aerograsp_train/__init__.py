"""Training, data synthesis, export and evaluation for aerograsp's Rotation-SqueezeDet.

Modules: `geometry` (oriented boxes, exact polygon IoU), `anchors` (the contract's R-anchors and
k-means), `decode` (the numpy reference decode + NMS of docs/CONTRACTS.md), `scene` (MuJoCo
synthetic scenes and labels), `data` (shard loading, crops, matching), `model`, `loss`.
"""
