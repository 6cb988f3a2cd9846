# Version 1 of `ood_size` (extends target@1); load it as `ood_size@1`.
# The target with a shorter, slimmer crisps can ("knock can, different size").
name: ood_size
version: 1
description: target, with a smaller pringles can
extends: target@1
objects:
  pringles_can: {size_scale: 0.8, height_scale: 0.8, colour: [0.15, 0.35, 0.75], label_colour: [0.95, 0.95, 0.95]}
