# Settings of every stage. A profile (smoke | default | paper) overrides sections below;
# `--set section.key=value` on any stage's CLI overrides both. Unknown keys are errors.

default_material: leather

synth:
  renderer: mitsuba          # mitsuba | blender (Cycles; docs/blender.md). Each has its section below
  n_dirs: 10                 # n: n×n view and n×n light directions, n⁴ pairs
  grid_placement: centred    # centred: square points (i+0.5)/n per axis | edge: evenly from
                             # 0.01 to 0.99, reaching the square's edge (docs/conventions.md).
                             # edge on leather (64 validation pairs, train.mirror_share=0,
                             # lr 5e-4): 40.31 -> 36.75 dB; on the centred grid's ring, within
                             # 43.81 -> 39.01 and beyond 32.01 -> 31.39; training loss doubles
  resolution: 128            # R: texels per side of the tileable material
  samples_per_axis: 2        # s: s×s stratified rays per texel (4 samples)
  heldout_pairs: 64          # K off-grid (view, light) test pairs: only ever reported
  heldout_seed: 7
  validation_pairs: 64       # V off-grid pairs for every choice during or about training
  validation_seed: 8
  mirror_pairs: 1024         # M training pairs near the mirror configuration, beside the grid
                             # (docs/formats.md; 0: none): the view uniform, the half-vector
  mirror_deg: 15.0           # uniform within this angle of the normal (degrees). tiles, 64
                             # validation pairs (lr 5e-4): none 29.37 dB, worst pair 11.62 ->
                             # 29.94, worst 14.09 (pair 26, θh 5.2°: 16.8 -> 37.0; pair 21,
                             # grazing, θh 12.4°: 12.8 -> 20.4). 512 within 8° (and no
                             # continuous pair within 8°): 29.27, pair 21 at 7.5
                             # Again at today's defaults (tiles, 64 validation pairs, all / within
                             # / beyond, worst; make bench RUN=x, ring_split_validation): 15° 31.99
                             # / 33.77 / 27.78, worst 20.8; 8° (synth.mirror_deg=8) 31.31 / 32.74 /
                             # 27.91, worst 18.1. 4096 pairs (synth.mirror_pairs=4096, make bench
                             # MATERIAL=tiles RUN=mp4; 2-core AMD EPYC with AVX-512): 32.68 / 33.91
                             # / 29.76, worst 20.1, and with train.mirror_share=0.1 32.57 / 33.81 /
                             # 29.61, worst 20.7, against 1024's 32.93 / 34.22 / 29.89, worst 20.5
                             # (its worst pair 49, θh 3.0°, in all three): 1024 stay
  mirror_seed: 9
  edge_pairs: 3072           # E training pairs beyond the grid's outer ring (docs/formats.md; 0:
                             # none), drawn as the test pairs are and kept when the view or the
                             # light lies beyond it (θ > 64° here), where the grid extrapolates.
                             # Fabric, 64 validation pairs, all / within / beyond, worst (with
                             # train.edge_share 0.15 and train.interp_within_ring), in a first
                             # experiment: none 49.30 / 53.89 / 38.41, worst 19.8; 3072 50.88 /
                             # 53.09 / 45.65, worst 23.2; 1024 at share 0.05 (continuous pairs
                             # everywhere) 49.09 / 53.58 / 38.44, worst 18.2. make accuracy with
                             # them, validation all / beyond (without -> with): leather 43.56 /
                             # 35.18 -> 44.95 / 38.64, fabric 49.30 / 38.41 -> 51.60 / 46.39,
                             # tiles 31.99 / 27.78 -> 33.34 / 31.00, flat 46.88 / 45.07 -> 46.96
                             # / 46.75; metal lost (its entry)
  edge_seed: 10
  lift: orthographic         # orthographic | equal_area (docs/conventions.md)
  height_scale: 1.0          # multiplies each material's height amplitude
  parallax: auto             # none: a texel shows where its view ray hits the relief, as measured
                             # BTFs do | corrected: the surface point above the texel, for a
                             # shell-traced renderer (make render; docs/shell.md) | auto:
                             # corrected with mitsuba, none with blender (which cannot) and for
                             # measured BTFs. corrected against none, validation PSNR (60
                             # epochs, 64 pairs): leather 37.6 -> 40.2, fabric 35.3 -> 42.5,
                             # tiles 22.3 -> 29.1; metal 49.0 -> 48.1, so metal keeps none

mitsuba:                     # synth.renderer mitsuba: our rays over the height-field mesh, or
                             # direct BSDF evaluation when flat (synth/render.py)
  variant: auto              # auto | llvm_ad_rgb | scalar_rgb (auto: llvm when LLVM 19 is usable)

blender:                     # synth.renderer blender: Cycles on the CPU through bpy, in its own
                             # environment .venv-blender (synth/render_blender.py, docs/blender.md)
  samples: 0                 # samples per pixel; 0: s² (synth.samples_per_axis squared, as Mitsuba)
  threads: 0                 # Cycles' threads; 0: every core
  python: ""                 # "": .venv-blender (made on first use); else a python with bpy 5.0

train:
  # Every default below was chosen on validation pairs (display PSNR, default profile, the five
  # materials; the test pairs were not looked at). Figures are validation PSNR in dB.
  quant: int8                # int8 (Brevitas QAT) | none (same network in fp32)
  loss: display              # display | l1 | display_l2. display: L1 after the sRGB-shaped map
                             # (docs/model.md); at 20 epochs flat 27.3 -> 33.0, leather 31.1 ->
                             # 31.6, tiles 20.7 -> 21.1. display_l2 (its squared error) on
                             # leather, 64 pairs, lr 2e-3: 39.50 against 41.06
  interp: 0.5                # share of each batch at continuous directions, targets blended from
                             # the grid in the loss's space. 0 -> 0.5: leather 31.6 -> 34.8 (20
                             # epochs); at 60 epochs 0.5 beats 0.75 and 1.0 on flat (40.9, 40.5, 40.4)
                             # and 0.75 on fabric (35.3, 34.9)
  interp_cosine: true        # continuous targets blend value / cos θi and apply their own cos θi
                             # (docs/model.md): beyond the grid's ring they fall towards the
                             # horizon instead of holding the ring's value. 64 validation pairs,
                             # all / within / beyond the ring (make bench RUN=x SET=train.
                             # interp_cosine=false|true, results.json ring_split_validation):
                             # leather 41.94/46.07/32.18 -> 43.56/47.09/35.18, fabric 43.99/48.62/
                             # 33.01 -> 47.68/51.47/38.71, tiles 31.48/33.83/25.90 -> 31.99/33.77/
                             # 27.78, metal 59.75/58.95/61.63 -> 61.66/60.66/64.04, flat 42.35/
                             # 45.26/35.47 -> 46.88/47.64/45.07
  loop: fused                # fused (train/fastpath.py: native fetch and MLP step, Brevitas's scales) | brevitas (Brevitas modules, grid_sample)
  channels: 8                # per feature plane
  u_resolution: 0            # U plane, N×N; 0: the dataset's resolution (synth.resolution)
  hd_resolution: 25          # H and D planes, N×N. 50 -> 25 at 20 epochs: flat 37.3 -> 38.2, leather
                             # 34.8 -> 35.1, fabric 31.8 -> 32.2, tiles 22.1 -> 22.3, metal 47.5 -> 47.4
                             # Again at today's defaults (64 validation pairs, all / within /
                             # beyond): 50 on fabric 47.55 / 51.44 / 38.34 against 47.68 / 51.47 /
                             # 38.71, on tiles 31.43 / 32.82 / 28.14 against 31.99 / 33.77 / 27.78
  plane_init: 0.01           # std of the planes' random initial features (0.1 traps ~10% of layer-1
                             # inputs in clipping; metal, once kept at 0.1: 46.6 there, 48.3 at 0.01)
  hidden: 32                 # 16 | 32 | 64 (the widths the kernels are built for). fabric,
                             # tiles and flat use 64 (their entries below)
  output_input_bits: 12      # bits of the output layer's input (8 to 12; every other layer input
                             # is int8; docs/contract.md): the last hidden layer's activations,
                             # 2047 steps instead of 127. 64 validation pairs, all / within /
                             # beyond the ring, 8 -> 12 bits (make all MATERIAL=m RUN=b12
                             # SET=train.output_input_bits=12, ring_split_validation; 2-core AMD
                             # EPYC): metal 63.48/62.16/66.60 -> 64.62/63.05/68.32, flat 46.46/
                             # 46.36/46.70 -> 49.71/49.52/50.18, tiles 32.16/33.36/29.32 ->
                             # 32.83/34.05/29.94, leather 44.24/46.78/38.24 -> 44.25/46.63/38.61;
                             # fabric keeps 8 (its entry below)
  weight_scale: tensor       # tensor: one int8 weight scale per layer (max|w|/127) | row: one per
                             # output row (max|w_j|/127); model.json stores one per row either way.
                             # 64 validation pairs, all (tensor: make bench MATERIAL=m; row: make
                             # bench MATERIAL=m RUN=wr SET=train.weight_scale=row;
                             # ring_split_validation; 2-core AMD EPYC), tensor -> row: flat 49.86
                             # -> 49.96, tiles 32.23 -> 32.61, fabric 51.67 -> 51.28, leather
                             # 44.68 -> 45.03, metal 65.74 -> 64.92; mean -0.07, each within the
                             # spread of two seeds (metal's differ by 2 dB), so one scale stays
  epochs: 60                 # ends at the second warm restart. leather 34.8 (20), 37.1 (40), 37.9 (60)
                             # Twice the budget at today's defaults (epochs=120 restart_first=40,
                             # fabric, 64 validation pairs): 47.66 / 51.41 / 38.78 against 47.68 /
                             # 51.47 / 38.71: fabric's gap to the interpolated grid is not the budget
  qat_start: 0.0             # share of the epochs that train the float network (fp32) before
                             # quantization-aware training starts; the activation scales come
                             # from that epoch's statistics. 64 validation pairs, all (make all
                             # MATERIAL=m RUN=qs20 SET=train.qat_start=0.34, ring_split_validation;
                             # 2-core AMD EPYC), 0 -> 0.34 (epoch 20, the first restart): metal
                             # 64.62 -> 65.43 and at train.seed=1 62.67 -> 65.86, leather 44.25
                             # -> 44.56 and at seed 1 43.88 -> 44.37 (both use it: their
                             # entries below); flat 49.71 -> 49.46, tiles 32.83 -> 32.48, fabric
                             # 51.27 -> 50.38; 0.67 (epoch 40): flat 49.73, metal 64.31
  qat_lr: 0.0                # > 0 (with qat_start > 0): the quantization-aware epochs follow a
                             # cosine of their own from this rate down to lr_min, a fine-tune of
                             # the pretrained float network; 0: they keep the schedule's rate.
                             # flat, 64 validation pairs, all (make bench MATERIAL=flat RUN=qa
                             # SET='train.qat_start=0.75 train.qat_lr=2e-3'): 49.08 against 49.86;
                             # qat_start 0.34 (the float network at its first restart, 51.31 on
                             # the 32 pairs of log.csv) with qat_lr 2e-3: 49.62. Its first
                             # quantization-aware epochs raise the training loss from 0.0030 to
                             # 0.0045; it ends at 0.0035, above the 0.0034 of the default run
  samples_per_epoch: 2097152 # 128 batches; 60 epochs = 126M samples, 0.77 passes over the texel-pairs
  batch_size: 16384
  lr_max: 8.0e-3             # the schedule's peak and floor. 64 validation pairs (all, within
  lr_min: 8.0e-4             # the ring): leather (train.mirror_share=0) 5e-4 40.31, 43.81; 1e-3
                             # 40.76, 44.44; 2e-3 41.06, 44.78; 4e-3 41.83, 45.89; 8e-3 42.18,
                             # 46.32. tiles 5e-4 29.94, 31.91; 4e-3 31.18, 33.43; 8e-3 31.85,
                             # 34.23; 1.6e-2 (floor 1.6e-3): leather 41.87, 45.96, tiles 30.60,
                             # 32.66. Bracketed: 8e-3 is the best measured on both
                             # The floor alone, 8e-4 -> 8e-5 (64 validation pairs, all / within /
                             # beyond, make bench MATERIAL=m RUN=l5 SET=train.lr_min=8e-5 against
                             # RUN=d0, ring_split_validation; 2-core AMD EPYC with AVX-512): flat
                             # 49.67 / 49.52 / 50.02 -> 50.16 / 50.22 / 50.02, tiles 32.93 / 34.22
                             # / 29.89 -> 32.61 / 33.88 / 29.60, fabric 51.61 / 53.77 / 46.50 ->
                             # 51.29 / 53.54 / 45.96, leather 44.51 / 47.16 / 38.24 -> 44.12 /
                             # 46.87 / 37.61, metal 65.83 / 64.86 / 68.11 -> 66.45 / 65.31 /
                             # 69.16; mean +0.02 dB. It steadies flat's last epochs (validation
                             # 48.3-49.9 dB from epoch to epoch at 8e-4, 48.7-50.2 at 8e-5) but
                             # gains nothing overall: 8e-4 stays
  restart_first: 20          # epochs to the first restart; period doubles after
  restart_mult: 2
  weight_decay: 0.01
  ema: 0.0                   # the shipped weights are an exponential moving average of the steps'
                             # (decay per step; 0: the last step's), started again at each restart.
                             # 0.999 on flat, 64 validation pairs: int8 49.49 -> 47.88 (make bench
                             # RUN=ema SET=train.ema=0.999), its fp32 network 52.04 -> 52.61 (make
                             # train SET='train.quant=none train.eval_pairs=64 train.ema=0.999',
                             # log.csv's last val_psnr): the int8 weights are fitted to their rounding
  select_epochs: 10          # the run keeps the best of its last K epochs on the first eval_pairs
                             # validation pairs (each epoch of the window evaluated); 0: the last.
                             # Chosen on the validation pairs the choice never read, 32-63 (make
                             # bench RUN=r SET='train.eval_pairs=32 train.select_epochs=0|10', the
                             # mean of results.json's splits.validation_per_pair[32:]; 2-core AMD
                             # EPYC, AVX2), 0 -> 10: flat 49.61 -> 49.93, leather 43.92 -> 44.55,
                             # tiles 32.19 -> 32.00, metal 65.96 -> 66.76, fabric 50.22 -> 51.81;
                             # mean +0.63 dB
  edge_share: 0.15           # share of each batch at the edge pairs' exact images
  interp_within_ring: true   # continuous pairs (train.interp) within the grid's outer ring only,
                             # where the grid interpolates; beyond it the edge pairs teach. Fabric,
                             # 3072 edge pairs at 0.15, validation: false 48.41 / 51.14 / 41.96
                             # (the extrapolated targets fight the edge pairs), true 50.88 /
                             # 53.09 / 45.65
  mirror_share: 0.05         # share of each batch at the mirror pairs' exact images (with them,
                             # no continuous target is blended from an exact mirror pair)
                             # 0.1 on tiles (64 validation pairs): 31.28 / 33.11 / 26.96, worst
                             # 18.1, against 31.99 / 33.77 / 27.78, worst 20.8
  plane_lr: 1.0              # the planes' learning rate, a multiple of the schedule's. leather,
                             # lr 5e-4, train.log's 16 validation pairs: 10 -> 38.06 against
                             # 38.93 at 60 epochs; 0.3 -> 36.19 against 37.33 at epoch 30
                             # 3 at today's defaults, fabric: 46.74 / 50.28 / 38.34 against 47.68 /
                             # 51.47 / 38.71
  plane_decay: 0.01          # the planes' weight decay (AdamW's, decoupled)
  scale_lr: 0.1              # the activation quantizers' learned scales' learning rate, a multiple
                             # of the schedule's (0: kept at the statistics phase's value). The
                             # scales' parameters are 0.6-4 (Brevitas learns s·qmax), and a step of
                             # Adam moves one by up to the rate, 8e-3 at the schedule's peak.
                             # 64 validation pairs, all / within / beyond the ring, worst (1.0:
                             # make accuracy at e2cb439; 0.1: make bench MATERIAL=m RUN=sl1
                             # SET=train.scale_lr=0.1, ring_split_validation; 2-core AMD EPYC),
                             # 1.0 -> 0.1: flat 49.86 / 50.08 / 49.35, 26.6 -> 50.20 / 50.31 /
                             # 49.95, 25.1; tiles 32.23 / 33.36 / 29.55, 18.2 -> 32.99 / 34.31 /
                             # 29.85, 22.4; fabric 51.67 / 54.00 / 46.16, 26.4 -> 51.47 / 53.83 /
                             # 45.88, 25.8; leather 44.68 / 47.42 / 38.19, 18.7 -> 44.80 / 47.54 /
                             # 38.30, 18.5; metal 65.73 / 64.54 / 68.57, 21.7 -> 66.37 / 65.65 /
                             # 68.09, 25.2; mean +0.33 dB. flat at 0 (make bench MATERIAL=flat
                             # RUN=sl0 SET=train.scale_lr=0): 49.46. At train.seed=1 (RUN=s1a
                             # SET='train.seed=1 train.scale_lr=0.1' against RUN=s1b at 1.0), all,
                             # 1.0 -> 0.1: flat 49.65 -> 49.23, tiles 33.60 -> 33.20 (worst 21.5 ->
                             # 15.8), fabric 50.81 -> 50.89, leather 44.44 -> 44.38, metal 65.41 ->
                             # 65.45; mean -0.15 dB. Over both seeds +0.09 dB, inside their spread:
                             # no gain shown, none lost; 0.1 stays
  seed: 0
  eval_every: 10             # epochs between validation PSNR evaluations (log.csv)
  eval_pairs: 32             # validation pairs used for that evaluation and select_epochs' choice
  max_bad_steps: 50          # consecutive non-finite steps that stop the run
  threads: 1                 # threads of the native MLP step (torch's ops stay on one). 2 measured
                             # slower end to end here (299k against 320k samples/s): the next batch
                             # is already made on the second core

export:
  format_version: 4          # 2 adds the U plane's synthesis tables (docs/synthesis.md), 3 each layer
                             # input's bits (a wide output-layer input needs it), 4 a weight scale
                             # per output row (train.weight_scale=row needs it); 1 to 3 still load

synthesis:
  # Structure-preserving synthesis of U at render time (docs/synthesis.md). Inference tiles U
  # unless asked to synthesize (make synthesize, --synthesis); the export stores these settings.
  tile_scale: 4.0            # tiles per exemplar period along u and v (a tile is a quarter of it).
                             # Chosen on validation seeds (make synthesize, docs/synthesis.md): on the
                             # stochastic materials (leather, metal) 4 matches the procedural surface
                             # best; regular ones (fabric, tiles) are best tiled at any scale
  curve: [[0, 0], [0.6, 0.15], [0.9, 0.5], [1, 1]]   # Bézier T on the normalized ACF: identity is
                             # [[0,0],[1/3,1/3],[2/3,2/3],[1,1]]; lower inner points keep more structure
  seed: 0                    # draws the offset table
  n_offsets: 2048            # offsets in the table (a power of two)
  lut_size: 8192             # entries of each channel's inverse look-up table

synthesize:
  # make synthesize: one patch rendered tiled and synthesized (identity, steep and the curve above)
  wo: [0.3, 0.2, 0.93]       # view and light directions (normalized)
  wi: [-0.4, 0.3, 0.87]
  size: 2048                 # samples per side of the patch
  periods: 8                 # exemplar periods across it

render:
  # make render: the neural material on a plane patch, untraced and shell-traced, against a
  # Mitsuba reference of the same displaced patch (docs/shell.md)
  width: 320                 # pixels
  height: 240
  fov: 40.0                  # horizontal field of view of the perspective camera, degrees
  view_elevation: 15.0       # camera degrees above the patch plane (grazing)
  view_azimuth: 35.0
  light: [-0.35, 0.5, 0.6]   # direction towards the light
  cylinder_light: [-0.4, -0.6, 0.7]   # the cylinder scene's (axis x, camera on the −y side)
  shadows: false             # shadow rays through the height field (traced render). Off: the
                             # BTF already holds the relief's self-shadowing, and they would count
                             # it twice where the relief shadows itself (leather at render.light
                             # does not: on and off both 40.6 dB against Mitsuba; the 36.6 dB
                             # measured with them before was shadow acne, fixed 2026-12-18)
  tracer: compiled           # the shell tracer: compiled (infer_cuda/shell_trace.h on every core)
                             # | numpy (the reference); the same bytes (docs/shell.md)
  spp: 32                    # samples per pixel of the Mitsuba reference
  repeats: 3                 # timing repeats of the cost figures
  periods: 8                 # the large surface: exemplar periods along each side of the patch
  synthesis: on              # on: the large surface also synthesized (U and height, with the
                             # export's synthesis tables and the synthesis section's settings)
                             # beside the tiled one | off: tiled only (docs/synthesis.md)
  surface_elevation: 35.0    # the large surface's camera, degrees above it (repetition shows)

infer:
  backend: auto              # auto (cuda when a GPU is present, else emulator) | emulator | cuda
  dequant: fp32              # fp32 | half
  emulator: compiled         # compiled | numpy
  packing: fp32              # the CUDA kernel's inputs: fp32 (exact) | fp16 (the paper's) | unorm16
                             # (uv fp32, h2/d2 unorm16); the emulator is given the same decoded values

bench:
  repeats: 5
  warmup: 1
  samples: 1000000           # samples per timing repeat
  slow_samples: 32768        # of those, for the torch simulations (fp32, fake_quant): 20-100x slower
  report_pairs: 3            # the worst test pairs in the report's panel (then the median and the best)
  stress_glossy: 1           # 1: make stress trains the glossy material twice (linear, log1p; smoke size)
  # make stress fails when more of a layer's int8 inputs than this clip at ±127 (default profile,
  # measured: at most 0.6% in any layer of the five materials).
  stress_max_saturation: 0.01

sweep:
  # make sweep: points of sets.<points>, each a list of overrides run as its own named run
  # (sweep-<point>); a point with none is the default run. docs/benchmarks.md has the study.
  points: small              # small: about an hour on this 2-core machine | large: for a cluster
  workers: 1                 # points at a time. Here one: training already keeps both cores busy
  sets:
    small:
      base: []
      hidden16: [train.hidden=16]
      hidden32: [train.hidden=32]  # the paper's width; a point equal to the material's own
      hidden64: [train.hidden=64]  # settings links the base run's outputs instead of training
      hd50: [train.hd_resolution=50]
      hd100: [train.hd_resolution=100]
      u_half: [train.u_resolution=64]
      budget2x: [train.samples_per_epoch=4194304]
      fp32: [train.quant=none]
    large:
      base: []
      hidden16: [train.hidden=16]
      hidden32: [train.hidden=32]
      hidden64: [train.hidden=64]
      hd50: [train.hd_resolution=50]
      hd100: [train.hd_resolution=100]
      u_half: [train.u_resolution=64]
      budget2x: [train.samples_per_epoch=4194304]
      budget4x: [train.samples_per_epoch=8388608]
      hidden64_budget4x: [train.hidden=64, train.samples_per_epoch=8388608]
      hd50_budget4x: [train.hd_resolution=50, train.samples_per_epoch=8388608]
      hidden16_hd12: [train.hidden=16, train.hd_resolution=12]
      fp32: [train.quant=none]
      fp32_budget4x: [train.quant=none, train.samples_per_epoch=8388608]
    smoke:                   # the test suite's: three points on the smoke profile
      base: []
      small: [train.hidden=16, train.u_resolution=8]
      fp32: [train.quant=none]

pipeline:
  executor: local            # local | ray: synth renders its grid views as Ray tasks, make all
                             # MATERIALS="a b" runs whole pipelines as tasks (docs/cluster.md)

ray:
  address: ""                # "": start a local cluster for the run; "auto" or host:port: join one
  num_cpus: 0                # CPUs of a local cluster; 0: this machine's
  workers: 0                 # synth's renderer actors; 0: one per CPU of the cluster
  cpus_per_material: 1       # CPUs a material's whole-pipeline task declares (make all MATERIALS=…)

materials:
  # A material may set its own synth and train keys (materials.<m>.synth, .train).
  # output_space (docs/model.md): linear | log1p | sqrt, each material's chosen on validation
  # pairs (int8, 60 epochs, 64 pairs, make accuracy). sqrt against the earlier space: metal
  # 48.95 -> 55.62 (log1p before), flat 40.84 -> 42.20, fabric 42.45 -> 42.61. Leather and
  # tiles keep linear: at today's defaults, 64 validation pairs (`make all MATERIAL=leather
  # RUN=sqrt SET=material.output_space=sqrt`, bench/results.json splits.validation against the
  # default run's), leather linear 42.20 against sqrt 42.23 (within the ring 46.28, 46.36),
  # tiles linear 31.85 against sqrt 31.01 (34.23, 33.20).
  # leather trains its float network for the first third of the epochs (train.qat_start 0.34;
  # validation 44.25 -> 44.56, and 43.88 -> 44.37 at train.seed=1; its fp32 network 45.05:
  # make train RUN=fp32v SET='train.quant=none train.eval_pairs=64', log.csv's last val_psnr).
  # leather: width 64, as the others (2-core AMD EPYC with AVX-512, 2026-12-25). 64 validation
  # pairs, all / within / beyond the ring, worst pair (make bench MATERIAL=leather RUN=lh64
  # SET=train.hidden=64, and with train.seed=1, ring_split_validation): 44.51 / 47.16 / 38.24,
  # 19.2 -> 46.05 / 48.76 / 39.63, 19.6; at seed 1 44.34 / 47.26 / 37.41, 18.5 -> 46.77 /
  # 49.56 / 40.18, 20.7. Its fp32 network gains less (make train
  # MATERIAL=leather RUN=fp32v64 SET='train.quant=none train.eval_pairs=64', log.csv's last
  # val_psnr: 45.05 at width 32, RUN=fp32v above, -> 47.05), so the int8 network's gap to it
  # widens, 0.54 -> 1.00 dB. The cost is inference
  # time (the widths side by side: make sweep MATERIAL=leather); width 32 is the paper's.
  # At width 64, one weight scale per output row (train.weight_scale=row, the default's
  # comment has the measurement at width 32): RUN=lh64wr SET=train.weight_scale=row, and with
  # train.seed=1 against the two runs above: 46.05 / 48.76 / 39.63 -> 46.48 / 49.21 / 40.03,
  # seed 1 46.77 / 49.56 / 40.18 -> 46.92 / 49.77 / 40.18; the fp32 network has no weight
  # scales, so the gap to it narrows with them. Flat and fabric at width 64 lost with them
  # (RUN=fwr, 51.48 -> 50.55; RUN=fabwr, 51.61 -> 51.07) and keep one scale a layer.
  leather:  {generator: leather, seed: 11, output_space: linear, train: {qat_start: 0.34, hidden: 64, weight_scale: row}}
  # fabric: width 64 on 64 validation pairs (all / within / beyond the ring; make bench
  # RUN=h64 SET=train.hidden=64, ring_split_validation): 49.30 / 53.89 / 38.41 against 47.68 /
  # 51.47 / 38.71 at width 32. Its weave interpolates almost perfectly between grid directions
  # (57 dB within the ring), and neither H and D at 50, twice the budget nor plane_lr 3 moved
  # width 32 (train's comments): the network's width does. The cost is inference time (the
  # widths side by side: make sweep MATERIAL=fabric). Its output layer's input stays int8:
  # 12 bits gave 49.70 / 51.69 / 45.00 against 51.27 / 53.35 / 46.35 (train.seed 0, the
  # default), and with train.seed=1 50.56 / 52.97 / 44.88 against 50.45 / 52.79 / 44.90: within
  # the two seeds' spread, and the default seed's run is what ships.
  fabric:   {generator: fabric,  seed: 12, output_space: sqrt, train: {hidden: 64, output_input_bits: 8}}
  # tiles: width 64, as fabric. 64 validation pairs, all / within / beyond the ring, worst pair
  # (make bench MATERIAL=tiles RUN=h64 SET=train.hidden=64, and with train.seed=1;
  # ring_split_validation; 2-core AMD EPYC with AVX-512, 2026-12-25): width 32 32.93 / 34.22 /
  # 29.89, worst 20.5 (seed 1: 33.31 / 34.58 / 30.30, worst 22.5); width 64 34.34 / 35.75 /
  # 31.01, worst 23.0 (seed 1: 34.41 / 35.70 / 31.35, worst 23.7). Both seeds gain 1.1-1.4 dB.
  # Its inference costs what fabric's does.
  tiles:    {generator: tiles,   seed: 13, output_space: linear, train: {hidden: 64}}
  # metal: its dimples are half a texel deep, and on validation pairs the corrected dataset is
  # worse (48.1 against 49.0 dB uncorrected, 60 epochs): it keeps parallax none. Its batches
  # hold the edge pairs at a share of 0.05, with continuous pairs drawn over the whole square
  # (interp_within_ring false). Validation pairs, all / within / beyond the ring, worst
  # (make all MATERIAL=metal RUN=... SET='synth.edge_pairs=3072 train.edge_share=...'):
  # no edge pairs 61.66 / 60.66 / 64.04, 25.4; share 0.05 63.12 / 61.93 / 65.92, 25.2;
  # 0.05 within the ring only 60.73 / 59.12 / 64.53, 21.7; 0.15 57.72 / 56.70 / 60.13, 21.7;
  # 0.15 within the ring only (the other materials' setting) 60.72 / 59.10 / 64.57, 22.6.
  # Its first third of the epochs trains the float network (train.qat_start 0.34: validation
  # 64.62 -> 65.43, and 62.67 -> 65.86 at train.seed=1; the fp32 network of the same budget
  # gives 66.05): the one material where both seeds gained. Width 64, 64 validation pairs, all /
  # within / beyond the ring, worst pair (make bench MATERIAL=metal RUN=mh64
  # SET=train.hidden=64, and with train.seed=1; ring_split_validation; 2-core AMD EPYC with
  # AVX-512, 2026-12-25): width 32 65.83 / 64.86 / 68.11, worst 21.3 (seed 1: 65.23 / 63.50 /
  # 69.34, worst 23.4); width 64 66.20 / 64.85 / 69.39, worst 23.2 (seed 1: 65.42 / 64.04 /
  # 68.68, worst 21.7). Both seeds gain a little (0.37 and 0.19 dB, inside the 0.6 between the
  # seeds), and the int8 network's gap to the fp32 network of its width narrows: 0.84 -> 0.34
  # dB on the validation pairs (fp32 66.67 at width 32, 66.54 at 64; python -m train
  # --set train.quant=none). Its inference costs what fabric's does.
  metal:    {generator: metal,   seed: 14, output_space: sqrt,
             synth: {parallax: none},
             train: {edge_share: 0.05, interp_within_ring: false, qat_start: 0.34, hidden: 64}}
  # flat: width 64. 64 validation pairs, all / within / beyond the ring, worst pair (make bench
  # MATERIAL=flat RUN=fh64 SET=train.hidden=64, and with train.seed=1; ring_split_validation;
  # 2-core AMD EPYC with AVX-512, 2026-12-25): width 32 49.67 / 49.52 / 50.02, worst 24.3 (seed
  # 1: 49.91 / 50.08 / 49.50, worst 23.3); width 64 51.48 / 50.82 / 53.02, worst 31.2 (seed 1:
  # 51.01 / 50.68 / 51.80, worst 29.9). Its fp32 network gains less (52.64 -> 53.36), so the
  # int8 network's gap to it narrows (3.0 -> 1.9 dB; docs/model.md).
  flat:     {generator: flat,    seed: 15, output_space: sqrt, train: {hidden: 64}}

profiles:
  smoke:
    synth: {n_dirs: 2, resolution: 16, samples_per_axis: 1, heldout_pairs: 4, validation_pairs: 4,
            mirror_pairs: 4, edge_pairs: 4}
    train: {epochs: 2, samples_per_epoch: 65536, batch_size: 4096, eval_every: 1, eval_pairs: 4,
            restart_first: 2, hd_resolution: 8}
    bench: {repeats: 3, samples: 65536, report_pairs: 2}
    synthesis: {n_offsets: 256, lut_size: 1024}
    synthesize: {size: 256, periods: 4}
    render: {width: 200, height: 150, spp: 8, repeats: 1}
    sweep: {points: smoke, workers: 2}
  default: {}
  paper:
    synth: {resolution: 800}
    train: {epochs: 300, samples_per_epoch: 50000000, batch_size: 65536}
