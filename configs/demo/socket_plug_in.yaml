# lerobot-imagine demo --config_path=configs/demo/socket_plug_in.yaml
task: SocketPlugIn
seed: 0
noise: 0.0
output_dir: outputs/demo/socket_plug_in
frames: 8
image_size: 128
