# Where the base policy is pre-trained: black cloth on the table, neutral white light.
name: source
description: black cloth workspace, neutral overhead light (pre-training domain)
table:
  colour: [0.07, 0.07, 0.08]
  texture: noise
  texture_colour: [0.12, 0.12, 0.13]
  texture_repeat: 6
  specular: 0.05
  shininess: 0.05
background:
  colour: [0.55, 0.57, 0.6]
lighting:
  ambient: [0.3, 0.3, 0.3]
  headlight: [0.2, 0.2, 0.2]
  lights:
    - pos: [0.5, -0.6, 1.6]
      direction: [0.0, 0.35, -1.0]
      diffuse: [0.6, 0.6, 0.6]
      specular: [0.2, 0.2, 0.2]
    - pos: [1.4, 0.4, 1.2]
      direction: [-0.8, -0.3, -0.8]
      diffuse: [0.25, 0.25, 0.25]
      specular: [0.05, 0.05, 0.05]
      cast_shadow: false
