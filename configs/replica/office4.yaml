# Replica office4 (NICE-SLAM layout, folder replica/office4 or Replica/office4; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/office4
