"""Files <-> core types: meshes, landmarks, template resources, AU sets, exports."""
