# Version 2 of `ood_reflective` (extends target@2); load it as `ood_reflective@2`.
# The target on a glossy white acrylic sheet ("push bowl, new background": specular reflections).
# Reflections are rendered even at the fast render quality, because they are the point of this domain.
name: ood_reflective
version: 2
description: target, on a reflective white acrylic surface
extends: target@2
table:
  colour: [0.92, 0.92, 0.9]
  texture: plain
  reflectance: 0.35
  specular: 0.8
  shininess: 0.9
