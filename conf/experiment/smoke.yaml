# @package _global_
# CPU smoke run: a few tiny scenes through every stage in minutes.
name: smoke
device: cpu
scenes:
  count: 3
  procedural:
    width: 32
    height: 32
    max_shapes: 4
    max_lights: 2
