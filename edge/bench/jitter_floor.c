/* Benchmark: the machine's timing jitter for a fixed compute load, no allocation, no I/O:
 * an n x n matrix-vector product `reps` times per iteration, 4000 iterations, percentiles.
 * gcc -O2 -o /tmp/jitter_floor edge/bench/jitter_floor.c && taskset -c 0 /tmp/jitter_floor 256 10 */
#include <stdio.h>
#include <time.h>
#include <stdlib.h>
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec*1e6+t.tv_nsec/1e3;}
int cmp(const void*a,const void*b){double x=*(double*)a,y=*(double*)b;return x<y?-1:x>y;}
int main(int argc,char**argv){ int n=atoi(argv[1]); int reps=atoi(argv[2]); /* n x n matrix */
 float *A=malloc(sizeof(float)*n*n),*B=malloc(sizeof(float)*n),*C=malloc(sizeof(float)*n); for(int i=0;i<n*n;i++)A[i]=i%7*0.1f; for(int i=0;i<n;i++)B[i]=i*0.01f;
 int N=4000; double *t=malloc(N*sizeof(double));
 for(int r=0;r<N;r++){ double t0=now(); for(int rep=0;rep<reps;rep++){ for(int i=0;i<n;i++){float s=0;for(int j=0;j<n;j++)s+=A[i*n+j]*B[j];C[i]=s;} B[rep%n]+=C[rep%n]*1e-9f;} t[r]=now()-t0;}
 qsort(t,N,sizeof(double),cmp); printf("n=%d (%.1f MB) reps=%d: p50 %.0f p90 %.0f p99 %.0f max %.0f  p99/p50 %.2f\n",n,n*n*4/1e6,reps,t[N/2],t[N*9/10],t[N*99/100],t[N-1],t[N*99/100]/t[N/2]);}
