# Generator override: the RSU cameras rendered at 512 x 288 (the tiny preset's 320 x 180 is too
# small for deploy/tiny-ipm-rsu1m-rsu512.yaml). Scenes are the same as without it for a seed.
rsu_image: {width: 512, height: 288}
