"""Offline: `mrm-predict` over files, folders, globs and videos."""
