# Version 2 of `ood_background` (extends target@2); load it as `ood_background@2`.
# The target with a plaid cloth on the table ("place mug, new background" in the paper).
name: ood_background
version: 2
description: target, with a red-and-cream plaid table cloth
extends: target@2
table:
  colour: [0.55, 0.12, 0.1]
  texture: plaid
  texture_colour: [0.9, 0.85, 0.7]
  texture_repeat: 5
