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
  # search: {x: [0.47, 0.57], y: [0.52, 0.62], z: [0.25, 0.35]}   # localization is not merged yet (issue 4):
  #   the occluder is taken as known at `position` until it lands
photo:
  path: null                      # simulated
  resolution: [126, 126]
  corners: null
  white_balance: null
  camera_matrix: null
  saturation: 0.98
model:
  quadrature: 4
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
solver:
  lam: 0.01
  iterations: 500
  tol: 1.0e-6
  monotone: false
  differencing: true
  upper_bound: null
localize:
  wall_resolution: [63, 63]
  quadrature: 2
  grid: [9, 9, 9]
  refine_steps: 3
  rank: 10
refine:
  enabled: true
  iterations: 6              # L-BFGS iterations per soft width
  widths: [1.0, 0.5, 0.25]   # soft-mask widths (model-wall pixels), annealed
  lr: 0.002
analysis:
  cfov: true
  crb: false
  crb_resolution: [10, 10]
  noise_sigma: 1.0
output:
  dir: runs/paper_synthetic
