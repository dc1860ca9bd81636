#version 450
// The graph's replay counter: incremented by the last node of every replay, so kernels
// of the next replay read the iteration index from GPU memory.
layout(local_size_x = 1) in;
layout(binding = 0) buffer Counter { uint value[]; } counter;
void main() { counter.value[0] += 1u; }
