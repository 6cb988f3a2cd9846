# Version 1 of `ood_background` (extends target@1); load it as `ood_background@1`.
# The target with a plaid cloth on the table ("place mug, new background" in the paper).
name: ood_background
version: 1
description: target, with a red-and-cream plaid table cloth
extends: target@1
table:
  colour: [0.55, 0.12, 0.1]
  texture: plaid
  texture_colour: [0.9, 0.85, 0.7]
  texture_repeat: 5
