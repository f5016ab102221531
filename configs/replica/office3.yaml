# Replica office3 (NICE-SLAM layout, folder replica/office3 or Replica/office3; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/office3
