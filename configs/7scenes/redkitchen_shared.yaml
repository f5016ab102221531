# The 300 real redkitchen frames in ../shared/data (relative to the repository root; see its
# PROVENANCE.md). For colour registration see redkitchen.yaml.
inherit_from: ../base.yaml
dataset:
  spec: ../shared/data/7scenes-redkitchen
  format: 7scenes
