"""What every layer shares: the user-error type, the strict TOML loader, the shipped data
folders and worker lifetimes. Imports nothing else of hybridmech."""
