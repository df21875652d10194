header:
  frame_id: camera_optical
height: 240
width: 320
distortion_model: plumb_bob
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [400.0, 0.0, 159.5, 0.0, 400.0, 119.5, 0.0, 0.0, 1.0]
R: [1, 0, 0, 0, 1, 0, 0, 0, 1]
P: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0]
binning_x: 0
binning_y: 0
