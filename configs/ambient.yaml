# paper_synthetic.yaml with ambient light: a smooth background term at signal-to-background ratio
# 1.0 added to the simulated photo (simulate.sbr). Everything else as configs/paper_synthetic.yaml.
# A free background also takes the information that tells a translation of the card parallel to
# the wall from a shift of the scene (pose CRB with a free scene: 4-13 cm, experiments/ambient_crb.py),
# but for the scene rectangle's edges: a scene lit up to them (simulate.scene=builtin:rings) is
# localized within 5 mm from this one photo, the shapes scene (dark there) is not, and the run warns
# (pose_crb: a lattice neighbour of the estimate scores about as well). With an ambient frame (the
# scene dark) use configs/ambient_frame.yaml.
# Run:  torchperiscope run configs/ambient.yaml
scene:
  x: [0.021, 0.429]
  z: [0.136, 0.4445]
  resolution: [50, 50]
wall:
  depth: 1.03
  x: [0.521, 0.9582]
  z: [0.048, 0.4852]
occluder:
  mesh: card
  size: 0.05
  position: [0.52, 0.57, 0.30]    # the true pose, also the simulation's (simulate.position: null)
  rotation: null
  search: {x: [0.45, 0.57], y: [0.50, 0.62], z: [0.25, 0.37]}   # localize in this box (the truth is off its grid points)
photo:
  path: null                      # simulated
  ambient: null                   # an ambient frame (same camera and exposure, the hidden scene dark), subtracted
  ambient_drift: false            # true: the lamps' drift since the frame (a factor per channel) profiled out of the refinement's score
  ambient_exposures: 1            # the ambient frame is the mean of this many exposures (less noise: 1 / n)
  flat: null                      # the camera's flat-field frame (same lens, aperture, focus; a uniform target), divided out
  truth: null                     # what the hidden scene showed (image, or a .mat's ground_truth), for metrics of a measured photo
  resolution: [126, 126]
  corners: null
  white_balance: null
  camera_matrix: null
  saturation: 0.98
  impulses: 8.0                   # pixels beyond 7 of their 8 neighbours by > 8 noise levels (hot, dead, fireflies): repaired; null: off
model:
  quadrature: 6                   # sources per scene patch (the published 6 x 6)
  emitter: [0, 0]                 # Lambertian scene
  visibility: hard
  soft_width: 1.0
  dtype: float32
  device: auto
simulate:
  scene: builtin:shapes           # a torchperiscope.simulate.BUILTIN_SCENES name, or an image path
  resolution: [100, 100]
  photo_resolution: [1008, 1008]
  quadrature: 8
  snr_db: 45
  sbr: 1.0
  poisson_peak: null
  emitter: null
  position: null
  seed: 0
  lamp_shadows: true              # the occluder also shadows ambient lamps farther from the wall than it
  lamp_distance: [0.3, 1.5]       # the lamps' distances from the wall (wall widths; farther: smoother light)
  lamp_height: [-1, 2]            # their heights above the field of view's lower edge (wall widths)
solver:
  lam: 0.001                     # normalized TV weight: within 0.3 dB of the best at 25^2-50^2 (experiments/fig5_fig7_reconstruction.py)
  iterations: 200                 # within 0.01 dB of 500 at 50^2 (2.4 s vs 11 s)
  tol: 1.0e-5
  monotone: false
  differencing: true
  upper_bound: null
  background: 2                   # ambient model: degree of the smooth wall polynomial left free (2: a lit room)
localize:
  grid: [7, 7, 7]                 # first grid over occluder.search
  widths: [3.0, 1.5, 0.75]        # one annealed stage per soft width (model-wall pixels)
  scene_resolution: [16, 16]      # the cheap search model
  wall_resolution: [63, 63]       # a free background needs the finer wall (the 32^2 search ended 9-30 mm off)
  quadrature: 2
  beam: 3                         # the later stages follow the first grid's 3 best local maxima: one coarse grid point off the truth outscored its basin (rings scene: 2 of 20 photos 45-48 mm off -> 0.8 / 1.3 mm)
  method: profile                 # no Occam factor: with a free background it biases the pose (experiments/ambient_localization.py)
  background: 6                   # ambient model: degree of the wall polynomial projected out (lamp light is not quadratic)
  rank: 10
  gain: null                      # degree of a free smooth wall gain (2) for photos not flat-fielded: vignetting, uneven wall (experiments/mismatch.py)
refine:
  enabled: true
  widths: [0.5, 0.25]             # soft widths (model-wall pixels), annealed
  scene_resolutions: [[16, 16], [16, 16]]   # the search's model: finer scenes flatten the pose score once a free background has taken its smooth part
  wall_resolutions: [[63, 63], [63, 63]]
  iterations: [8, 4]              # L-BFGS iterations per width (8 at the last width moves between lattice points: 2.9 / 2.4 / 2.7 -> 2.6 / 2.6 / 3.6 mm on layouts 0-2)
  spread: [0.003, 0.009]          # 13 starts (the estimate, +-3 and +-9 mm along x, y, z: 9 mm ~ one step of the 16^2 scene grid's pose lattice), the best-scoring end kept (experiments/ambient_localization.py)
  max_step: 0.01                  # metres one width may move a start (0.04 with localize.gain: its coarse models are biased in depth)
  method: null                    # the refinement's score (null: localize.method)
  background: null                # as localize: lamp light minus a degree-6 polynomial is < 0.1 sigma per pixel (degree 4: up to 0.33)
  hops: 2                         # the kept end moves to a lattice neighbour (one scene patch's shift) that scores higher, up to twice
analysis:
  cfov: true
  crb: false
  crb_resolution: [10, 10]
  noise_sigma: 1.0
  pose_crb: true                  # the estimated pose's Cramér–Rao bound (noise estimated from the photo); warns when it exceeds 5 mm
  pose_check: true                # with a known pose (occluder.search null): 2 iterations of the first refinement width from it; warns where the photo prefers another pose
output:
  dir: runs/ambient
