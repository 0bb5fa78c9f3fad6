%YAML 1.2
---
names:
   - cam01
   - cam02
   - cam03
K_cam01: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1400., 0., 960.5, 0., 1401., 540.5, 0., 0., 1. ]
dist_cam01: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.20000000000000001, 0.10000000000000001, 0.001, -0.002,
       0.01 ]
H_cam01: 1080
W_cam01: 1920
K_cam02: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1410., 0., 960.5, 0., 1411., 540.5, 0., 0., 1. ]
dist_cam02: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
H_cam02: 1080
W_cam02: 1920
K_cam03: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1420., 0., 960.5, 0., 1421., 540.5, 0., 0., 1. ]
dist_cam03: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.10000000000000001, 0., 0., 0., 0. ]
H_cam03: 1080
W_cam03: 1920
