# TUM RGB-D fr3_office (folder tum/fr3_office or tum/rgbd_dataset_freiburg3_office under the data root).
inherit_from: ../base.yaml
dataset:
  spec: tum/fr3_office
