"""The document: landmarks, registration runs, AU library, timeline. Evented, undoable, no Qt."""
