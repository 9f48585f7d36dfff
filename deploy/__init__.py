"""Launch and data: the process supervisor, workcell and job files, Zenoh configs."""
