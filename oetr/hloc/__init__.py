"""hloc's files (features.h5, matches.h5, pairs.txt) and the match step that writes them."""
