# The craniodrill work cell as Drake model directives. World = F_R (robot base frame),
# origin at the workspace centre on the rail plane, z up.
directives:
- add_model:
    name: arm8
    file: package://craniodrill/arm8.sdf
- add_weld:
    parent: world
    child: arm8::rail_base
- add_model:
    name: clamp
    file: package://craniodrill/clamp.sdf
- add_weld:
    parent: world
    child: clamp::clamp_base
- add_model:
    name: top_camera
    file: package://craniodrill/top_camera.sdf
- add_weld:
    parent: world
    child: top_camera::camera_body
    X_PC:
      translation: [0, 0, 0.300]
