# Replica office2 (NICE-SLAM layout, folder replica/office2 or Replica/office2; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/office2
