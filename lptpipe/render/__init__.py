"""Pictures of a work dir's labels: bird's-eye-view frames and videos of the tracks (lptpipe render), and a
recording of a whole scene for the Rerun viewer (lptpipe view). Pure functions from points and labels to images or
log calls; the commands read the files and write the outputs."""
