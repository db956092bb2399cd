import bpy
scene = bpy.context.scene
scene.pbvr.repetition_level = 128
scene.pbvr.subpixel_level = 2
scene.pbvr.target_error = 0.005
scene.pbvr.max_repetitions = 1024
