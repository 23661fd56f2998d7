# Settings of every stage. A profile (smoke | default | paper) overrides sections below;
# `--set section.key=value` on any stage's CLI overrides both. Unknown keys are errors.

default_material: leather

synth:
  renderer: mitsuba          # mitsuba (ray-traced height field, or direct BSDF eval when flat)
  variant: auto              # auto | llvm_ad_rgb | scalar_rgb (auto: llvm when LLVM 19 is usable)
  n_dirs: 10                 # n: n×n view and n×n light directions, n⁴ pairs
  resolution: 128            # R: texels per side of the tileable material
  samples_per_axis: 2        # s: s×s stratified rays per texel (4 samples)
  heldout_pairs: 64          # K off-grid (view, light) test pairs: only ever reported
  heldout_seed: 7
  validation_pairs: 64       # V off-grid pairs for every choice during or about training
  validation_seed: 8
  lift: orthographic         # orthographic | equal_area (DESIGN §2)
  height_scale: 1.0          # multiplies each material's height amplitude

train:
  quant: int8                # int8 (Brevitas QAT) | none (same network in fp32)
  loop: fused                # fused (train/fastpath.py: native fetch and MLP step, Brevitas's scales) | brevitas (Brevitas modules, grid_sample)
  channels: 8                # per feature plane
  hd_resolution: 50          # H and D planes, N×N
  plane_init: 0.01           # std of the planes' random initial features (0.1 traps ~10% of layer-1 inputs in clipping)
  hidden: 32
  epochs: 20                 # ends at the first warm restart
  samples_per_epoch: 2097152 # 128 batches; 20 epochs = 42M samples (measured 1.2-3.3 min here)
  batch_size: 16384
  lr_max: 5.0e-4
  lr_min: 5.0e-5
  restart_first: 20          # epochs to the first restart; period doubles after
  restart_mult: 2
  weight_decay: 0.01
  seed: 0
  eval_every: 5              # epochs between held-out PSNR evaluations
  eval_pairs: 16             # held-out pairs used for that evaluation
  max_bad_steps: 50          # consecutive non-finite steps that stop the run
  threads: 1                 # torch threads; 1 because on 2 shared cores OpenMP's barriers stall
                             # when another process holds the second core (measured 4x slower at 2)

export:
  format_version: 1

infer:
  backend: auto              # auto (cuda when a GPU is present, else emulator) | emulator | cuda
  dequant: fp32              # fp32 | half
  emulator: compiled         # compiled | numpy

bench:
  repeats: 5
  warmup: 1
  samples: 1000000           # samples per timing repeat
  report_pairs: 4            # held-out pairs shown as reference | prediction | error
  stress_glossy: 1           # 1: make stress trains the glossy material twice (linear, log1p; smoke size)
  # make stress fails when more of a layer's int8 inputs than this clip at ±127 (default profile,
  # measured: at most 0.6% in any layer of the five materials).
  stress_max_saturation: 0.01

materials:
  # A material may set its own train keys. metal keeps planes at std 0.1: at 0.01 its held-out
  # PSNR fell from 44.1 to 37.9 dB (int8, bench.quant_vs_fp32), while leather gained 3.6 dB,
  # flat 2.6, fabric 0.7 and tiles lost 0.15.
  leather:  {generator: leather, seed: 11, output_space: linear}
  fabric:   {generator: fabric,  seed: 12, output_space: linear}
  tiles:    {generator: tiles,   seed: 13, output_space: linear}
  metal:    {generator: metal,   seed: 14, output_space: log1p, train: {plane_init: 0.1}}
  flat:     {generator: flat,    seed: 15, output_space: linear}

profiles:
  smoke:
    synth: {n_dirs: 2, resolution: 16, samples_per_axis: 1, heldout_pairs: 4, validation_pairs: 4}
    train: {epochs: 2, samples_per_epoch: 65536, batch_size: 4096, eval_every: 1, eval_pairs: 4,
            restart_first: 2, hd_resolution: 8}
    bench: {repeats: 3, samples: 65536, report_pairs: 2}
  default: {}
  paper:
    synth: {resolution: 800}
    train: {epochs: 300, samples_per_epoch: 50000000, batch_size: 65536}
