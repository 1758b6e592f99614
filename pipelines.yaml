# Named datagen pipelines. `datagen build --pipeline NAME` (and `synth`, `inspect`) take their
# settings from here; flags given on the command line override them. Relative paths are relative
# to the current folder. `build:` keys are the flags of `datagen build` (with underscores).

# The embedded default: synthetic scenes rendered on the CPU (no download needed). `make demo` uses
# it: many small scenes, so that a few CPU minutes of training see varied data; the last two scenes
# are held out for validation.
synthetic:
  source: synthetic
  root: demo/synthetic          # rendered here on first use
  out: demo/shards
  synth:
    scenes: 24
    views: 10
    seed: 0
    long_side: 256
  build:
    pairs_per_scene: 40
    min_overlap: 0.1
    max_overlap: 0.7
    seed: 0
    val_scenes: [synth022, synth023]

# MegaDepth in the D2-Net/LoFTR or glue-factory layout (see README, "Data layouts"). IMC2021
# scenes are excluded; 0015 and 0022 form the validation split.
megadepth:
  source: megadepth
  root: data/megadepth
  out: data/shards/megadepth
  options:
    trust_pickle: false         # scene_info .npz files are pickles: enable only for files you trust
  build:
    exclude: imc2021
    val_scenes: ["0015", "0022"]
    pairs_per_scene: 200
    max_size: 1200              # the paper resizes the long side to 1200
    depth_size: 320

# Any COLMAP workspace (or a folder of workspaces) with images/ and sparse/.
colmap:
  source: colmap
  root: data/colmap
  out: data/shards/colmap
  options:
    depth: geometric
  build:
    pairs_per_scene: 200
    max_size: 1200
