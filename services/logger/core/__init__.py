"""The logger's core: MCAP recording and reading of raw bus payloads (no zenoh)."""

from services.logger.core.recorder import McapRecorder, log_file_name, log_files, read_log

__all__ = ["McapRecorder", "log_file_name", "log_files", "read_log"]
