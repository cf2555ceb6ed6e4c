# lerobot-imagine demo --config_path=configs/demo/peg_in_hole.yaml
task: PegInHole
seed: 0
noise: 0.0
output_dir: outputs/demo/peg_in_hole
frames: 8
image_size: 128
