"""What every layer may use: errors and exit codes, atomic files, progress bars, stdout output."""
