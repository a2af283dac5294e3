"""Running the method end to end: resumable phases, the experiment (methods x seeds), the demo."""
