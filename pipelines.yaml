# Named datagen pipelines. `datagen <command> --pipeline NAME` takes its settings from here;
# flags given on the command line override them. Relative paths are relative to the current folder.

# The embedded default: synthetic scenes rendered on the CPU (no download needed). `make demo` uses it.
synthetic:
  source: synthetic
  root: demo/synthetic
  synth:
    scenes: 3
    views: 8
    seed: 0
    long_side: 640

# MegaDepth in the D2-Net/LoFTR or glue-factory layout (see README, "Data layouts").
megadepth:
  source: megadepth
  root: data/megadepth
  options:
    trust_pickle: false   # scene_info .npz files are pickles: enable only for files you trust

# Any COLMAP workspace (or a folder of workspaces) with images/ and sparse/.
colmap:
  source: colmap
  root: data/colmap
  options:
    depth: geometric
