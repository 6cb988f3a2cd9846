# The target with a plaid cloth on the table ("place mug, new background" in the paper).
name: ood_background
version: 2  # extends target version 2 (its v1, on target@1: archive/ood_background@1.yaml)
description: target, with a red-and-cream plaid table cloth
extends: target
table:
  colour: [0.55, 0.12, 0.1]
  texture: plaid
  texture_colour: [0.9, 0.85, 0.7]
  texture_repeat: 5
