"""Configuration: the controller's one frozen, typed settings object from a TOML
file (settings), and the typed-TOML helpers and bounds it is built with (tables)."""
