# ScanNet scene0059_00 (NICE-SLAM layout: frames/{color,depth,pose}, intrinsic/).
inherit_from: ../base.yaml
dataset:
  spec: scannet/scene0059_00
