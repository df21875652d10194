# T_base_camera
unit: m
xyz: [0.27, 0.0, 0.9]
rpy: [3.141592653589793, -0.0, 0.0]
