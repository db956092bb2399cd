import bpy
scene = bpy.context.scene
scene.pbvr.repetition_level = 16
scene.pbvr.subpixel_level = 1
scene.pbvr.target_error = 0.0
scene.pbvr.max_repetitions = 256
