"""tracer: a wavefront CPU path tracer on embreex (Embree 4), numpy only."""
