# Experiment "D11" (Saunders, Murray-Bruce & Goyal, Nature 2019): LCD monitor scene, square card
# on a thin vertical bar. Geometry from /work/shared/reference/README.md; metres, scene plane y = 0,
# wall y = D.
# Reconstruct a photo with:  torchperiscope reconstruct PHOTO --config configs/d11.yaml --out DIR
scene:
  x: [0.021, 0.429]        # the 0.408 x 0.3085 m LCD, anchored at its largest-x, largest-z corner
  z: [0.136, 0.4445]
  resolution: [29, 36]     # 29 rows x 36 columns of 35 x 35-pixel LCD blocks
wall:
  depth: 1.03
  x: [0.521, 0.9582]       # camera FOV on the wall (a 0.4372 m square)
  z: [0.048, 0.4852]
occluder:
  mesh: card_with_bar
  size: 0.075
  position: [0.475, 0.570, 0.214]   # measured lower-left corner of the card
  rotation: null
  search: {x: [0.1, 0.6], y: [0.1, 0.6], z: [0.0, 0.3]}   # the published coarse search box
photo:
  path: null
  ambient: null                   # an ambient frame (same camera and exposure, the hidden scene dark), subtracted
  ambient_drift: false            # true: the lamps' drift since the frame (a factor per channel) profiled out of the refinement's score
  ambient_exposures: 1            # the ambient frame is the mean of this many exposures (less noise: 1 / n)
  flat: null                      # the camera's flat-field frame (same lens, aperture, focus; a uniform target), divided out
  truth: null                     # what the hidden scene showed (image, or a .mat's ground_truth), for metrics of a measured photo
  resolution: [126, 126]   # 1008 x 1008 Bayer-binned photo, binned 8x
  corners: null
  white_balance: null
  camera_matrix: null
  saturation: 0.98
  impulses: 8.0                   # pixels beyond 7 of their 8 neighbours by > 8 noise levels (hot, dead, fireflies): repaired; null: off
model:
  quadrature: 6            # the published reconstruction used 6 x 6 sources per block
  emitter: [1, 18]         # the published LCD model: cos^1 horizontally, cos^18 vertically
  visibility: hard
  soft_width: 1.0
  dtype: float32
  device: auto
solver:
  lam: 0.001                     # normalized TV weight: within 0.3 dB of the best at 25^2-50^2 (experiments/fig5_fig7_reconstruction.py)
  iterations: 1100         # the published FISTA cap
  tol: 1.0e-6
  monotone: false
  differencing: true
  upper_bound: null
  background: 0                   # ambient model: degree of the smooth wall polynomial left free (0: a constant; 2 in a lit room)
localize:
  grid: [9, 9, 9]                 # first grid over the published (large) search box
  widths: [0.25, 0.25, 0.25, 0.25]  # sharp model shadows (model-wall pixels) ...
  blur: [4, 4, 2, 1]              # ... with the photo and the model blurred alike (sd, model-wall pixels): a soft width blurs the model only, and with the LCD's cos^18 falloff prefers poses cm away (experiments/d11_localization.py)
  scene_resolution: [16, 16]      # the cheap search model
  wall_resolution: [32, 32]
  quadrature: 2
  method: evidence                # or profile (no Occam factor: lit rooms, configs/ambient.yaml) or projection (eq. 10 as published)
  background: 0                   # ambient model: degree of the wall polynomial projected out (0: a constant)
  rank: 10
  gain: null                      # degree of a free smooth wall gain (2) for photos not flat-fielded: vignetting, uneven wall (experiments/mismatch.py)
  gain_fallback: 2                # trust the photometry; when the run's gain test rejects it, localize again with this gain degree (into OUT/gain)
  emitter_fit: null               # or the emitter profiles to choose from, e.g. [[1, 8], [1, 12], [1, 18], [1, 25]]: searched with each, the best-scoring one modelled
refine:
  enabled: true
  widths: [0.5, 0.25]             # soft widths (model-wall pixels), annealed
  scene_resolutions: [[24, 24], [48, 48]]   # 48^2 last: with 32^2 the gain mode's optimum lies 8.6-9.8 mm off the truth (48^2: 3.3), trusted 1.8 -> 0.2 mm; 4-5 x the cost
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
  dir: runs/d11
