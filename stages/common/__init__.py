"""What every stage shares: errors, seeds, metrics, schedules, backends, progress."""
