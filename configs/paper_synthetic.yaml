# The paper's synthetic experiment (Section 5.1): a 0.05 x 0.05 m fronto-parallel card at
# (0.52, 0.57, 0.30) in the D11 geometry (the paper gives no scene plane or FOV for it), a
# 100 x 100 ground-truth scene rendered to a 1008 x 1008 RGB photo at 45 dB SNR, binned to 126 x 126,
# reconstructed at 50 x 50. Metres; scene plane y = 0, wall y = D.
# Run:  torchperiscope run configs/paper_synthetic.yaml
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
  quadrature: 6                   # sources per scene patch (the published 6 x 6; 4 x 4 loses 0.65 dB at 50^2, 2 dB at 25^2)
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
  sbr: null
  poisson_peak: null
  emitter: null
  position: null
  seed: 0
  lamp_shadows: true              # the occluder also shadows ambient lamps farther from the wall than it
solver:
  lam: 0.001                     # normalized TV weight: within 0.3 dB of the best at 25^2-50^2 (experiments/fig5_fig7_reconstruction.py)
  iterations: 200                 # within 0.01 dB of 500 at 50^2 (2.4 s vs 11 s)
  tol: 1.0e-5
  monotone: false
  differencing: true
  upper_bound: null
  background: 0                   # ambient model: degree of the smooth wall polynomial left free (0: a constant; 2 in a lit room)
localize:
  grid: [7, 7, 7]                 # first grid over occluder.search
  widths: [3.0, 1.5, 0.75]        # one annealed stage per soft width (model-wall pixels)
  moves: 2                        # times a later stage re-centres its grid on a best point at its face
  scene_resolution: [16, 16]      # the cheap search model
  wall_resolution: [32, 32]       # one [rows, columns], or one per width: [[32, 32], [32, 32], [63, 63]]
  quadrature: 2
  method: evidence                # or profile (no Occam factor: lit rooms, configs/ambient.yaml) or projection (eq. 10 as published)
  background: 0                   # ambient model: degree of the wall polynomial projected out (0: a constant)
  rank: 10
  gain: null                      # degree of a free smooth wall gain (2) for photos not flat-fielded: vignetting, uneven wall (experiments/mismatch.py)
refine:
  enabled: true
  widths: [0.5, 0.25]             # soft widths (model-wall pixels), annealed
  scene_resolutions: [[24, 24], [32, 32]]
  wall_resolutions: [[42, 42], [63, 63]]
  iterations: [8, 8]              # L-BFGS iterations per width (converged: 4 at the last width stopped 0.7 mm short)
  spread: []                     # extra starts at +-s (m) along x, y, z, the best-scoring end kept
  max_step: 0.01                  # metres one width may move a start (0.04 with localize.gain: its coarse models are biased in depth)
  method: null                    # the refinement's score (null: localize.method)
  background: null                # and ambient model (null: localize.background)
analysis:
  cfov: true
  crb: false
  crb_resolution: [10, 10]
  noise_sigma: 1.0
  pose_crb: true                  # the estimated pose's Cramér–Rao bound (noise estimated from the photo); warns when it exceeds 5 mm
  pose_check: true                # with a known pose (occluder.search null): 2 iterations of the first refinement width from it; warns where the photo prefers another pose
output:
  dir: runs/paper_synthetic
