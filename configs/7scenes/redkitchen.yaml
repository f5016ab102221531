# 7-Scenes redkitchen under the data root (7scenes/redkitchen).
# Colour is not registered to depth in 7-Scenes. Fitted on the 300 shared frames (colour edges vs
# depth discontinuities), the colour camera is fx = fy = 530, cx = 312.5, cy = 239; uncomment to
# resample colour onto the depth grid (median edge offset 5.0 px as given -> 1.6 px):
#   options:
#     color_intrinsics: {fx: 530.0, cx: 312.5, cy: 239.0}
inherit_from: ../base.yaml
dataset:
  spec: 7scenes/redkitchen
