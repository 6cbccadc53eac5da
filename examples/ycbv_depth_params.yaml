# `cellpose6d profile --params` for the real-sensor check: the depth-only network trained on
# synthetic renders of the YCB-Video meshes (docs/training.md, "real sensor"). Replace OUT with
# that training run's --out folder.
ycbv-depth:
  stage: pixelfusion-depth
  params: {weights: OUT/pixelfusion-depth.pt}
