"""Collision classes (contype / conaffinity bits) shared by the kitchen and the robot MJCF.

Only these pairs can collide (about 6x faster MJX than all-pairs):
gripper-handle, gripper-object, object-static, object-object. Static never meets static and
articulated fixture parts (doors, drawers, knobs) are held by joint limits instead of contacts.
Only boxes and planes collide, so every pair is one MJX implements (no box-cylinder or meshes).
"""
STATIC = 'contype="1" conaffinity="0" group="0"'   # counters, shelves, floor, drawer bin, tray
HANDLE = 'contype="2" conaffinity="0" group="0"'   # handles, knobs, levers, button, fridge handle bar
OBJECT = 'contype="4" conaffinity="5" group="0"'   # free objects: meet static and objects
GRIPPER = 'contype="8" conaffinity="6" group="0"'  # finger boxes: meet handles and objects
VISUAL = 'contype="0" conaffinity="0" group="1"'   # rendered only
