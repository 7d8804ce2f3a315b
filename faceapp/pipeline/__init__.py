"""The whole job, headless: what the CLI and the GUI both drive."""
