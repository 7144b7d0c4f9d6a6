# The paper's case study: an ulna at two thirds of its size, a level-2 sphere at the
# radial/semilunar (trochlear) notch and a level-1 spline along the coronoid process and
# the internal stress line of the shaft. Everything else stays at level 0.
#
# Region coordinates are in the mesh file's frame and units (metres here), as read off
# the model; arxeld applies the same units, scale and translation to them as to the mesh.
mesh: ../meshes/ulna.stl
units: m
scale: 0.6667
resolution: 8          # mm: level-2 children are 2 mm, the smallest arxel this nozzle prints
profile: anycubic-kossel
defaults:
  density: 0.3
  opacity: 0.5
regions:
  - name: radial-notch
    sphere: {center: [-0.010, -0.012, 0.006], radius: 0.014}
    level: 2
    density: 0.8
    opacity: 0.9
  - name: coronoid-stress-line
    spline:
      points:
        - [-0.010, -0.025, 0.008]
        - [-0.0155, -0.0442, 0.0126]
        - [-0.0138, -0.0711, 0.0195]
        - [-0.0111, -0.1017, 0.0244]
        - [-0.0078, -0.1392, 0.0280]
      radius: 0.009
      curve: catmull-rom
    level: 1
    density: 0.6
output:
  grid_json: true
  report_json: true
