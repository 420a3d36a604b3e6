"""The wire: the CAN matrix (dbc/hil.dbc), typed frames, E2E protection and the
codec. Shared by the controller and the plant; runs in the 10 ms loop."""
