# Evaluation scene 'red_wine': a 4 x 3 x 4 m grey room lit by one ceiling quad light.
camera:
  eye: [0.0, 2.2, 1.9]
  look_at: [0.0, 0.0, -0.2]
  up: [0.0, 1.0, 0.0]
  fov: 55.0
  width: 128
  height: 128
shapes:
- corner: [-2.0, 0.0, 2.0]
  edge_u: [4.0, 0.0, 0.0]
  edge_v: [0.0, 0.0, -4.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- corner: [-2.0, 3.0, -2.0]
  edge_u: [4.0, 0.0, 0.0]
  edge_v: [0.0, 0.0, 4.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- corner: [-2.0, 0.0, -2.0]
  edge_u: [4.0, 0.0, 0.0]
  edge_v: [0.0, 3.0, 0.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- corner: [2.0, 0.0, 2.0]
  edge_u: [-4.0, 0.0, 0.0]
  edge_v: [0.0, 3.0, 0.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- corner: [-2.0, 0.0, 2.0]
  edge_u: [0.0, 0.0, -4.0]
  edge_v: [0.0, 3.0, 0.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- corner: [2.0, 0.0, -2.0]
  edge_u: [0.0, 0.0, 4.0]
  edge_v: [0.0, 3.0, 0.0]
  material:
    albedo: [0.6, 0.6, 0.6]
    type: diffuse
  type: quad
- center: [0.0, 0.45, -0.2]
  radius: 0.3
  height: 0.9
  rotation: [0.0, 0.0, 0.0]
  material:
    ior: 1.35
    transmittance: [0.9, 0.15, 0.2]
    type: dielectric
  type: cylinder
lights:
- corner: [-0.3, 2.95, -0.3]
  edge_u: [0.6, 0, 0]
  edge_v: [0, 0, 0.6]
  power: [60.0, 60.0, 60.0]
  type: quad
name: red_wine
