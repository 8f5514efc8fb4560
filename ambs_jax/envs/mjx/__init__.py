"""The mjx backend: every world on the device (MJX / MuJoCo Warp physics, Warp ray tracing, frames straight into
the device replay). Needs ``pip install 'ambs_jax[mjx]'``.

    env     MJXEnv: a task's model, reset / step programs and rewards
    render  the Warp ray tracer, its pictures' settings, natural video composited on the device
    pool    MJXPool: the training loop's pool of all seeds' worlds
"""
