"""The dm-control backend: suite physics on the host, frames rendered by MuJoCo's OpenGL renderer.

    gl          the OpenGL backend, chosen before mujoco / dm_control are imported
    env         DMCEnv: one suite task as a pixel env (frame stack, action repeat, a background)
    backgrounds the background API (sources, decode, modes, suite_xml behind one import)
"""
