# Version 1 of `target` (until 2026-12-17): the reports up to full-2026-12-17-v4 measured this one.
# Load it as `target@1`.
# The deployment environment the base policy has not seen. Every number below that differs from
# `source` is one knob of the shift; scale them together to make the shift milder or harsher:
#   lighting  - warmer, dimmer key light from the other side, stronger fill
#   table     - brown felt instead of black cloth
#   camera    - a few cm and degrees off the nominal pose
#   spawn     - object regions shifted by a few cm and slightly wider
name: target
version: 1
description: brown felt, warm light from the left, camera moved 3 cm / 3 deg, spawn regions shifted 3 cm
extends: source
table:
  colour: [0.24, 0.17, 0.11]
  texture: noise
  texture_colour: [0.3, 0.22, 0.15]
  texture_repeat: 6
background:
  colour: [0.62, 0.58, 0.5]
lighting:
  ambient: [0.26, 0.23, 0.2]
  headlight: [0.16, 0.14, 0.12]
  lights:
    - pos: [0.6, 0.7, 1.5]
      direction: [-0.1, -0.45, -1.0]
      diffuse: [0.75, 0.62, 0.45]
      specular: [0.25, 0.2, 0.15]
    - pos: [1.3, -0.5, 1.0]
      direction: [-0.7, 0.4, -0.7]
      diffuse: [0.2, 0.22, 0.28]
      specular: [0.05, 0.05, 0.05]
      cast_shadow: false
camera:
  pos_offset: [0.03, -0.02, 0.02]
  pan_deg: 3.0
  tilt_deg: -2.0
  roll_deg: 1.0
spawn:
  offset: [0.03, 0.02]
  scale: 1.1
