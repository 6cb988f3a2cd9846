# Version 1 of `ood_reflective` (extends target@1); load it as `ood_reflective@1`.
# The target on a glossy white acrylic sheet ("push bowl, new background": specular reflections).
# Reflections are rendered even at the fast render quality, because they are the point of this domain.
name: ood_reflective
version: 1
description: target, on a reflective white acrylic surface
extends: target@1
table:
  colour: [0.92, 0.92, 0.9]
  texture: plain
  reflectance: 0.35
  specular: 0.8
  shininess: 0.9
