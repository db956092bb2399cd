import bpy
scene = bpy.context.scene
scene.pbvr.repetition_level = 512
scene.pbvr.subpixel_level = 3
scene.pbvr.target_error = 0.002
scene.pbvr.max_repetitions = 4096
