"""The processes of multiflex: thin asyncio + Zenoh shells around multiflex_core objects."""
