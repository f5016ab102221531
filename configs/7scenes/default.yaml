# Any 7-Scenes sequence folder (7scenes/<scene>): frame-NNNNNN.{color.png|jpg, depth.png, pose.txt}.
inherit_from: ../base.yaml
dataset:
  spec: 7scenes/redkitchen
