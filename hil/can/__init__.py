"""The CAN side of the controller: the matrix in ``dbc/``, end-to-end protection,
typed frames, the codec and receive-side validity. Bus-free: frames come in as
``(arbitration_id, data)`` and time as ``t_ns``."""
