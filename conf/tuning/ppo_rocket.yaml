# @package _global_
# rocket: actor and critics also read position, velocity and gravity in the body frame (sbrl.control.BodyFrameFeatures)
algo:
  networks:
    features: body_frame
