"""The two-branch PREFAIL risk network and its training: ``inputs`` (the input schema), ``config``,
``network`` (Flax), ``data`` and ``device_data`` (training windows on the host or the device),
``training`` (``fit``, Orbax checkpoints).
"""
