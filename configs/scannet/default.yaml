# Any ScanNet scene in the NICE-SLAM layout (scannet/<scene>). Colour is resized to the depth size
# and the depth intrinsics are used; frames whose pose is -inf/nan are skipped (the loader's
# invalid_poses default).
inherit_from: ../base.yaml
dataset:
  spec: scannet/scene0000_00
