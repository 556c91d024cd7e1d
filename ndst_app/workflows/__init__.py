"""User-level jobs, each one function taking one config dataclass and returning one result
dataclass; the CLI, the app, scripts and benches are thin adapters over them."""
