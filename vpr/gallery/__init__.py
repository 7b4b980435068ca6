"""Per-city galleries: versioned on disk, searched with faiss, filtered by geo-cells."""
