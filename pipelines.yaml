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

# Training data for the shipped `lite` model: worlds textured with real photographs (BSDS500, the
# training four fifths by datagen/synth/photos.py; ../shared/data/photos_bsds500 here, any folder of
# photos elsewhere). Six scenes in ten are planar photo-mosaic walls seen with zooms up to 8, tilts up
# to 50 degrees and rolls up to 45 (the extreme-view case, exact homographies); the rest are street
# worlds (parallax, occlusion). Overlaps down to 0.015 keep the 8x zooms (their wide view's overlap
# is about 1/64), up to 0.95 so that near-identical views teach the whole-image answer too.
#   datagen synth --pipeline photos --workers 2 && datagen build --pipeline photos --workers 2
photos:
  source: synthetic
  root: data/photos
  out: data/shards/photos
  synth:
    scenes: 320
    views: 10
    seed: 1
    long_side: 512
    textures: ../shared/data/photos_bsds500
    photo_split: train
    planar_share: 0.6
    photometric: 0.35
    points_per_view: 300
  build:
    pairs_per_scene: 40
    min_overlap: 0.015
    max_overlap: 0.95
    depth_size: 192
    seed: 0
    val_scenes: [synth312, synth313, synth314, synth315, synth316, synth317, synth318, synth319]

# The same kinds of worlds made from the held-out fifth of the photos, never seen in training: every
# scene is in the val split, for evaluation only (`oetr evaluate`, `oetr box-report`).
photos-heldout:
  source: synthetic
  root: data/photos-heldout
  out: data/shards/photos-heldout
  synth:
    scenes: 20
    views: 10
    seed: 2
    long_side: 512
    textures: ../shared/data/photos_bsds500
    photo_split: heldout
    planar_share: 0.5
    photometric: 0.35
    points_per_view: 300
  build:
    pairs_per_scene: 40
    min_overlap: 0.015
    max_overlap: 0.95
    depth_size: 192
    seed: 0
    val_scenes: [synth000, synth001, synth002, synth003, synth004, synth005, synth006, synth007, synth008, synth009, synth010, synth011, synth012, synth013, synth014, synth015, synth016, synth017, synth018, synth019]

# The hard cases a second training stage of the `lite` model was tried on (not shipped: see its model
# card): zooms up to 14 between views of a planar world (one view wholly inside the other at zoom 3-10),
# tilts up to 75 degrees, and three views in ten seen at night, by a thermal-like sensor or with low
# texture (datagen.synth.appearance). Overlaps down to 0.007 keep the 10x zooms (their wide view's
# overlap is about 1/100).
#   datagen synth --pipeline photos-hard --workers 2 && datagen build --pipeline photos-hard --workers 2
photos-hard:
  source: synthetic
  root: data/photos-hard
  out: data/shards/photos-hard
  synth:
    scenes: 200
    views: 10
    seed: 3
    long_side: 512
    textures: ../shared/data/photos_bsds500
    photo_split: train
    planar_share: 0.7
    photometric: 0.35
    planar_distance: [0.4, 5.6]
    max_tilt: 75
    appearance_share: 0.3
    points_per_view: 300
  build:
    pairs_per_scene: 40
    min_overlap: 0.007
    max_overlap: 0.95
    depth_size: 192
    seed: 0
    val_scenes: [synth194, synth195, synth196, synth197, synth198, synth199]

# Real photographs, reconstructed by the toolkit's own SfM path (`datagen reconstruct`: exhaustive pairs up to 100
# images, COLMAP's SIFT, one self-calibrated camera per device, pycolmap's mapping, a quality gate; see
# OUT/report.md), then built with depth interpolated from each view's SfM points (`depth: points`, gt "points":
# the dense definition between the points, and exact labels under the training's crops). Six scenes of different
# kinds are the validation split and never trained on.
#   datagen reconstruct --pipeline real-photos && datagen build --pipeline real-photos --workers 2
real-photos:
  source: colmap
  root: data/real-photos/workspaces
  out: data/shards/real-photos
  options:
    depth: points
  reconstruct:
    photos: ../shared/data/photo_collections
    out: data/real-photos
  build:
    pairs_per_scene: 200
    min_overlap: 0.05
    max_overlap: 0.95
    max_size: 1024
    depth_size: 384
    seed: 0
    val_scenes: [apl_building, palm_desert_drone, living_room, tum_office, llff_fern, kermit]
