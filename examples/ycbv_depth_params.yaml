# `cellpose6d profile --params` for the real-sensor check: the depth-only network trained on
# synthetic renders of the YCB-Video meshes (README, "Training the networks").
ycbv-depth:
  stage: pixelfusion-depth
  params: {weights: runs/ycbv-depth/pixelfusion-depth.pt}
