"""Sources: live devices and dive-folder files, one small interface per kind."""
