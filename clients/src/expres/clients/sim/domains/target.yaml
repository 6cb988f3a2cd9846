# The deployment environment the base policy has not seen. Every number below that differs from
# `source` is one knob of the shift; scale them together to make the shift milder or harsher:
#   lighting  - warmer, dimmer key light from the other side, stronger fill
#   table     - brown felt instead of black cloth
#   camera    - a few cm and degrees off the nominal pose
#   spawn     - object regions shifted by a few cm and slightly wider
#
# Version 2 (2026-12-17): version 1's shift (archive/target@1.yaml) scaled by 1.25, every knob together
# (value = source + 1.25 * (v1 - source); light positions as in v1). Why: the camera-randomised
# pre-training made the base robust to v1 (69.3% on it, `expres eval --domain target@1 --episodes 30
# --seed 100000`), leaving no room above it. The scale was the one of {1.0, 1.25, 1.5} whose base came
# closest to 40%, measured before any adaptation on it, on calibration layouts no report uses
# (`--episodes 20 --seed 200000`): 1.0 -> 69%, 1.25 -> 40%, 1.5 -> 5%.
name: target
version: 2
description: brown felt, warm light from the left, camera moved 3.75 cm / 3.75 deg, spawn regions shifted 3.75 cm
extends: source
table:
  colour: [0.2825, 0.195, 0.1175]
  texture: noise
  texture_colour: [0.345, 0.245, 0.155]
  texture_repeat: 6
background:
  colour: [0.6375, 0.5825, 0.475]
lighting:
  ambient: [0.25, 0.2125, 0.175]
  headlight: [0.15, 0.125, 0.1]
  lights:
    - pos: [0.6, 0.7, 1.5]
      direction: [-0.1, -0.45, -1.0]
      diffuse: [0.7875, 0.625, 0.4125]
      specular: [0.2625, 0.2, 0.1375]
    - pos: [1.3, -0.5, 1.0]
      direction: [-0.7, 0.4, -0.7]
      diffuse: [0.1875, 0.2125, 0.2875]
      specular: [0.05, 0.05, 0.05]
      cast_shadow: false
camera:
  pos_offset: [0.0375, -0.025, 0.025]
  pan_deg: 3.75
  tilt_deg: -2.5
  roll_deg: 1.25
spawn:
  offset: [0.0375, 0.025]
  scale: 1.125
