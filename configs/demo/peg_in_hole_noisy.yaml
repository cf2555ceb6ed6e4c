# The expert with its noise knob turned up: how failure demonstrations look.
task: PegInHole
seed: 3
noise: 2.5
output_dir: outputs/demo/peg_in_hole_noisy
frames: 8
image_size: 128
