# The target with a shorter, slimmer crisps can ("knock can, different size").
name: ood_size
version: 2  # extends target version 2 (its v1, on target@1: archive/ood_size@1.yaml)
description: target, with a smaller pringles can
extends: target
objects:
  pringles_can: {size_scale: 0.8, height_scale: 0.8, colour: [0.15, 0.35, 0.75], label_colour: [0.95, 0.95, 0.95]}
